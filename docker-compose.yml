# shipsync over a Zenoh router: one container per service, each a Zenoh client with its own credentials.
#
#   python deploy/make_credentials.py      # once: deploy/secrets/{zenoh_users,<service>} (git-ignored)
#   docker compose up --build              # everything on one machine
#   open http://localhost:9090             # Rerun web viewer
#
# Across machines, each host starts only its part, e.g. on the main ship
#   SHIPSYNC_ROUTER=tcp/<router-host>:7447 docker compose up --no-deps plant-main sensor-main helm
# (docs/DEPLOY.md lists what each host runs and which settings change).
name: shipsync

x-service: &service
  image: shipsync:0.1.0
  build: .
  init: true
  restart: on-failure   # a service that ends with its run stays down; a crash is restarted
  stop_signal: SIGTERM
  stop_grace_period: 5s
  depends_on: [router]
  environment:
    # user = the service name; password read from /run/secrets/<service> (mounted below, never in the image)
    SHIPSYNC_ZENOH_CREDENTIALS_DIR: /run/secrets

services:
  router:
    image: eclipse/zenoh:1.10.2   # = the eclipse-zenoh Python package the services use
    command: ["-c", "/etc/zenoh/router.json5"]
    restart: unless-stopped
    ports: ["7447:7447"]
    volumes:
      - ./deploy/router.json5:/etc/zenoh/router.json5:ro
    secrets: [zenoh_users]        # -> /run/secrets/zenoh_users, the router's password dictionary
    environment:
      RUST_LOG: info

  plant-main:
    <<: *service
    command: ["shipsync-plant", "--ship", "main", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [plant-main]

  plant-supply:
    <<: *service
    command: ["shipsync-plant", "--ship", "supply", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [plant-supply]

  sensor-main:
    <<: *service
    command: ["shipsync-sensor", "--ship", "main", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [sensor-main]

  sensor-supply:
    <<: *service
    command: ["shipsync-sensor", "--ship", "supply", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [sensor-supply]

  observer:
    <<: *service
    command: ["shipsync-observer", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [observer]

  controller:
    <<: *service
    command: ["shipsync-controller", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [controller]

  helm:
    <<: *service
    command: ["shipsync-helm", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [helm]

  monitor:
    <<: *service
    command: ["shipsync-monitor", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [monitor]

  clock:   # real time: waits until every service holds its liveliness token, then announces tick 0
    <<: *service
    command: ["shipsync-clock", "--clock", "realtime", "--wait-for", "logger,viewer", "--keep-states", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [clock]

  logger:
    <<: *service
    command: ["shipsync-logger", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--out", "/data/${SHIPSYNC_RUN_ID:-fleet}", "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [logger]
    volumes:
      - recordings:/data

  viewer:
    <<: *service
    command: ["shipsync-viewer", "--viewer", "web", "--web-port", "9090", "--grpc-port", "9876", "--mode", "client",
              "--connect", "${SHIPSYNC_ROUTER:-tcp/router:7447}", "--run-id", "${SHIPSYNC_RUN_ID:-fleet}",
              "--scenario", "${SHIPSYNC_SCENARIO:-paper}"]
    secrets: [viewer]
    ports:
      - "9090:9090"   # Rerun web viewer
      - "9876:9876"   # its data stream (the browser connects here too)

volumes:
  recordings: {}

secrets:
  zenoh_users: { file: ./deploy/secrets/zenoh_users }
  plant-main: { file: ./deploy/secrets/plant-main }
  plant-supply: { file: ./deploy/secrets/plant-supply }
  sensor-main: { file: ./deploy/secrets/sensor-main }
  sensor-supply: { file: ./deploy/secrets/sensor-supply }
  observer: { file: ./deploy/secrets/observer }
  controller: { file: ./deploy/secrets/controller }
  helm: { file: ./deploy/secrets/helm }
  monitor: { file: ./deploy/secrets/monitor }
  clock: { file: ./deploy/secrets/clock }
  logger: { file: ./deploy/secrets/logger }
  viewer: { file: ./deploy/secrets/viewer }
