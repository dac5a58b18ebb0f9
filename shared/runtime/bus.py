"""Zenoh session helpers: the shared bus arguments, one put path, one receive path, liveliness.

Every service takes the same bus arguments (:func:`add_bus_arguments`); without any, a service joins
a peer-to-peer bus on loopback with multicast scouting off: it listens on ``tcp/127.0.0.1:7447`` when
that port is free (the first one up becomes the meeting point) and on a port of its own, and connects to
``tcp/127.0.0.1:7447``; gossip then links every peer to every other, so data takes one hop.
``shipsync up`` hands its children an explicit meeting point of its own instead.

Wire format. The payload is the contract's protobuf bytes (:func:`shipsync.wire.contract.encode`), unchanged,
so the logger records it as is. A small attachment carries the bus header :data:`HEADER`
``(seq, k, epoch_ns)``: the message's sequence number (the node's ``seq``; a per-key count for
messages without one, such as ``foxglove.PoseInFrame``), the tick it was put at, and the real-time
run's epoch (wall clock of tick 0 in ns; 0 in lockstep). Lockstep matches acknowledgements by
``(key, seq)`` from this header, so a corrupted payload still counts as arrived; a real-time service
that starts late learns the run's tick grid from any message it receives.

Put path. Every put of a service goes through :attr:`Writer.put_path`, a callable
``(suffix, payload, seq, t, k)``. A fault-injection layer wraps it (``writer.put_path =
Layer(writer.put_path, ...)``); if the wrapper has a ``tick(t, k)`` method it is called once at the start
of every tick, before the node publishes, so that messages it held back can be released in sim time.
Only the lockstep control plane (``clock/tick``, ``clock/ack/*``) bypasses it.

Receive path. :class:`Reader` subscribes to a set of key suffixes and hands every sample either to a
handler on the zenoh network thread or to a queue; :meth:`Reader.decode` rejects undecodable and
non-finite payloads (counted, never raised).

Liveliness: every service holds a token ``alive/{service}`` (:func:`declare_alive`); :class:`AliveWatcher`
follows which services of a run are alive.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from shipsync.errors import UserError
from shipsync.wire.contract import (
    ALIVE,
    POSE_KIND,
    ContractError,
    KeySeq,
    decode,
    encode,
    finite,
    key,
    kind_for_suffix,
    root,
)

if TYPE_CHECKING:
    import zenoh

MODES: tuple[str, ...] = ("peer", "client", "router")
DEFAULT_PORT = 7447
DEFAULT_RUN_ID = "default"
SCOUTING_DELAY_MS = 50  # see zenoh_config
HEADER = struct.Struct("<qqq")  # seq, k (tick of the put), epoch_ns (real time: wall ns of tick 0)
ENV_USER = "SHIPSYNC_ZENOH_USER"
ENV_PASSWORD_FILE = "SHIPSYNC_ZENOH_PASSWORD_FILE"
ENV_CREDENTIALS_DIR = "SHIPSYNC_ZENOH_CREDENTIALS_DIR"


class BusError(UserError):
    """The bus cannot be opened as configured (bad endpoint, unreadable config file, refused login)."""


# --------------------------------------------------------------------------------------------
# arguments and configuration
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class BusOptions:
    """How a process joins the bus. Empty ``connect``/``listen`` and ``mode=None`` mean the defaults
    (or, with ``config``, whatever that file says)."""

    run_id: str = DEFAULT_RUN_ID
    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config: str | None = None
    user: str | None = None
    password_file: str | None = None

    def child_args(self) -> list[str]:
        """The command-line arguments that make another process join the same bus."""
        out = ["--run-id", self.run_id]
        if self.mode:
            out += ["--mode", self.mode]
        for e in self.connect:
            out += ["--connect", e]
        for e in self.listen:
            out += ["--listen", e]
        if self.config:
            out += ["--config", self.config]
        return out


def _run_id(text: str) -> str:
    try:
        root(text)
    except ContractError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _endpoint(text: str) -> str:
    proto, sep, addr = text.partition("/")
    if not sep or not proto or not addr:
        raise argparse.ArgumentTypeError(f"endpoint {text!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447")
    return text


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus (Zenoh)")
    g.add_argument("--connect", action="append", default=[], type=_endpoint, metavar="ENDPOINT",
                   help=f"endpoint to connect to (repeatable; default tcp/127.0.0.1:{DEFAULT_PORT})")
    g.add_argument("--listen", action="append", default=[], type=_endpoint, metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default loopback only)")
    g.add_argument("--mode", choices=MODES, default=None, help="Zenoh mode (default peer)")
    g.add_argument("--config", metavar="FILE", default=None,
                   help="a Zenoh JSON5 config file; --mode/--connect/--listen override it")
    g.add_argument("--run-id", type=_run_id, default=DEFAULT_RUN_ID, metavar="ID",
                   help=f"namespace of every key, shipsync/ID/... (default {DEFAULT_RUN_ID!r})")
    g.add_argument("--user", default=None,
                   help=f"Zenoh user name for router authentication (default ${ENV_USER})")
    g.add_argument("--password-file", default=None, metavar="FILE",
                   help=f"file holding that user's password (default ${ENV_PASSWORD_FILE}, "
                        f"or ${ENV_CREDENTIALS_DIR}/USER)")


def bus_options(ns: argparse.Namespace, *, service: str | None = None) -> BusOptions:
    """:class:`BusOptions` from parsed arguments; credentials fall back to the environment, the user
    name to the service name when only a credentials directory is given."""
    user = ns.user or os.environ.get(ENV_USER) or None
    pw = ns.password_file or os.environ.get(ENV_PASSWORD_FILE) or None
    cred_dir = os.environ.get(ENV_CREDENTIALS_DIR)
    if pw is None and cred_dir:
        user = user or service
        if user:
            pw = str(Path(cred_dir) / user)
    return BusOptions(run_id=ns.run_id, mode=ns.mode, connect=tuple(ns.connect), listen=tuple(ns.listen),
                      config=ns.config, user=user, password_file=pw)


def zenoh_config(opts: BusOptions) -> zenoh.Config:
    """The ``zenoh.Config`` for these options (see the module docstring for the defaults)."""
    import zenoh

    if opts.config:
        path = Path(opts.config)
        if not path.is_file():
            raise BusError(f"bus config {opts.config}: no such file")
        try:
            conf = zenoh.Config.from_file(str(path))
        except (zenoh.ZError, ValueError) as exc:
            raise BusError(f"bus config {opts.config}: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        # session open waits (up to this long) for the links to the peers gossip told it about; by
        # default 500 ms, which a link that loses a connect race at start-up waits out in full. What
        # is put before a link is up is covered: lockstep waits for every token, real time repeats
        # its start (shipsync.runtime.lockstep)
        conf.insert_json5("scouting/delay", str(SCOUTING_DELAY_MS))
        conf.insert_json5("listen/exit_on_failure", "false")
    try:
        if opts.mode or not opts.config:
            conf.insert_json5("mode", json.dumps(opts.mode or "peer"))
        mode = opts.mode or ("peer" if not opts.config else None)
        connect, listen = list(opts.connect), list(opts.listen)
        if not opts.config and not connect and not listen:
            hub = f"tcp/127.0.0.1:{DEFAULT_PORT}"
            connect = [hub]
            listen = [hub, "tcp/127.0.0.1:0"] if mode != "client" else []
        elif not opts.config and not listen and mode == "peer":
            listen = ["tcp/127.0.0.1:0"]  # reachable by the peers gossip tells about it
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if listen or (not opts.config and mode == "client"):
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if opts.user:
            if not opts.password_file:
                raise BusError(f"bus user {opts.user!r} given without a password file")
            try:
                password = Path(opts.password_file).read_text(encoding="utf-8").strip()
            except OSError as exc:
                raise BusError(f"password file {opts.password_file}: {exc.strerror or exc}") from None
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(opts.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    except zenoh.ZError as exc:
        raise BusError(f"bus options: {exc}") from None
    return conf


ONE_RX_THREAD = "(rx:(worker_threads:1))"  # zenoh's runtime configuration (ZENOH_RUNTIME)


def one_receive_thread() -> None:
    """Run zenoh's receive side on one thread in this process (``ZENOH_RUNTIME``, unless already set);
    call before the process opens its first session. Callbacks that all take the GIL gain nothing from
    a second receive thread (zenoh's default is one per core) but hand-offs of the GIL between the
    two: a lockstep tick is about 7 % shorter with one (docs/DESIGN.md, "Callbacks"). Not for the
    logger, whose samples go to a Rust-side queue without the GIL, nor for the launcher, whose children
    would inherit it."""
    os.environ.setdefault("ZENOH_RUNTIME", ONE_RX_THREAD)


def open_session(opts: BusOptions) -> zenoh.Session:
    """Open a session (use it as a context manager so it is always closed)."""
    import zenoh

    conf = zenoh_config(opts)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(opts.connect + opts.listen) or opts.config or "defaults"
        raise BusError(f"cannot open the bus ({where}): {exc}") from None


def bounded(fn: Callable[[], object], timeout_s: float, what: str) -> bool:
    """Run ``fn`` (a zenoh teardown call: ``undeclare``, ``close``) on a helper thread, waiting at most
    ``timeout_s``. True when it returned in time; False (and ``fn`` left running on its daemon
    thread) when not, so a teardown that hangs inside zenoh never keeps a service from finishing
    its own work. Exceptions of ``fn`` are raised here."""
    box: list[BaseException] = []

    def run() -> None:
        try:
            fn()
        except BaseException as exc:  # handed to the caller below
            box.append(exc)

    t = threading.Thread(target=run, name=f"teardown-{what}", daemon=True)
    t.start()
    t.join(timeout_s)
    if box:
        raise box[0]
    return not t.is_alive()


TEARDOWN_S = 3.0  # longest wait for one zenoh teardown step (undeclare, close)


def close_bounded(steps: Iterable[tuple[str, Callable[[], object]]], timeout_s: float = TEARDOWN_S) -> str | None:
    """Run teardown ``(what, fn)`` steps in order, each :func:`bounded`; returns the ``what`` of the first
    step that hung (the later ones are skipped), or None. A service calls it after its own output is
    finished, so a hang inside zenoh costs nothing but the wait."""
    for what, fn in steps:
        if not bounded(fn, timeout_s, what):
            return what
    return None


def teardown(session: Any, token: Any = None, writer: Writer | None = None, *,
             say: Callable[[str], None]) -> None:
    """Undeclare ``token``, close ``writer``'s publishers, close ``session`` (any may be None), each step
    bounded; a step that hangs is reported through ``say`` and the rest skipped. For a service whose
    own output (a file) is already finished: a hang here must not turn a clean stop into a SIGKILL."""
    steps: list[tuple[str, Callable[[], object]]] = []
    if token is not None:
        steps.append(("liveliness token", token.undeclare))
    if writer is not None:
        steps.append(("publishers", writer.close))
    if session is not None:
        steps.append(("session", session.close))
    if (hung := close_bounded(steps)) is not None:
        say(f"closing the {hung} took over {TEARDOWN_S:g} s; exiting without waiting for it")


@contextlib.contextmanager
def session_scope(opts: BusOptions, *, who: str = "shipsync") -> Iterator[zenoh.Session]:
    """:func:`open_session` for a ``with`` block whose close is bounded (:data:`TEARDOWN_S`): a close
    that hangs inside zenoh is left behind with a warning, so the service still exits by itself."""
    session = open_session(opts)
    try:
        yield session
    finally:
        if not bounded(session.close, TEARDOWN_S, "session"):
            print(f"{who}: closing the zenoh session took over {TEARDOWN_S:g} s; exiting without waiting",
                  file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# put path
# --------------------------------------------------------------------------------------------

class PutPath(Protocol):
    """Where every put of a service goes: ``(suffix, payload, seq, t, k)``; may define ``tick(t, k)``."""

    def __call__(self, suffix: str, payload: bytes, seq: int, t: float, k: int) -> None: ...


def payload_of(msg: Any) -> bytes:
    """Wire bytes of a contract message (dataclass) or of a ``foxglove.PoseInFrame``."""
    if hasattr(msg, "KIND"):
        return encode(msg)
    return msg.SerializeToString()


class Writer:
    """All puts of one service. ``publish(suffix, msg, t, k)`` encodes and sends through
    :attr:`put_path`; :meth:`take_puts` returns the ``(key, seq)`` actually put since the last call."""

    def __init__(self, session: zenoh.Session, run_id: str, *, block: bool = True,
                 epoch_ns: int = 0) -> None:
        import zenoh

        self.session = session
        self.run_id = run_id
        self.epoch_ns = epoch_ns
        # BLOCK (the default, real time too): DROP gives up on a put after 1 ms of a busy transmit queue,
        # which on a loaded machine loses bursts such as a plant's state + pose; and DROP with express
        # drops whole bursts outright. A stalled subscriber stalls a BLOCK publisher only once the TCP
        # buffers are full (minutes at these rates), and a dead one closes its link at once.
        self._cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.express = block
        self._pubs: dict[str, Any] = {}
        self._counters: dict[str, int] = {}
        self._puts: list[KeySeq] = []
        self.published = 0
        self.put_path: PutPath = self.raw_put

    def publisher(self, suffix: str) -> Any:
        pub = self._pubs.get(suffix)
        if pub is None:
            pub = self.session.declare_publisher(key(self.run_id, suffix), congestion_control=self._cc,
                                                 express=self.express)
            self._pubs[suffix] = pub
        return pub

    def raw_put(self, suffix: str, payload: bytes, seq: int, t: float, k: int) -> None:
        """The innermost put: the zenoh put with the bus header, recorded for the tick's ack."""
        self.publisher(suffix).put(payload, attachment=HEADER.pack(seq, k, self.epoch_ns))
        self._puts.append(KeySeq(suffix, seq))
        self.published += 1

    def begin_tick(self, t: float, k: int) -> None:
        hook = getattr(self.put_path, "tick", None)
        if hook is not None:
            hook(t, k)

    def publish(self, suffix: str, msg: Any, t: float, k: int) -> None:
        seq = getattr(msg, "seq", None)
        if seq is None:
            seq = self._counters.get(suffix, 0) + 1
            self._counters[suffix] = seq
        self.put_path(suffix, payload_of(msg), int(seq), t, k)

    def take_puts(self) -> list[KeySeq]:
        out, self._puts = self._puts, []
        return out

    def control(self, suffix: str, msg: Any, k: int) -> None:
        """Lockstep control plane (tick, ack): straight to zenoh, never faulted, never in an ack."""
        self.publisher(suffix).put(encode(msg), attachment=HEADER.pack(int(msg.seq), k, self.epoch_ns))

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()


# --------------------------------------------------------------------------------------------
# receive path
# --------------------------------------------------------------------------------------------

_KEPT: set[int] = set()  # threads whose Python thread state is kept (see keep_thread_state)


def keep_thread_state() -> None:
    """Give the calling zenoh network thread a Python thread state that lives as long as the thread.

    A direct callback (``indirect=False``) runs on zenoh's own threads, which Python does not know:
    each call makes a thread state on entry and destroys it on return (``PyGILState_Ensure`` /
    ``_Release`` with nothing left over). One ``PyGILState_Ensure`` left unmatched keeps the state, so
    each later callback on that thread only takes the GIL. That saves about a fifth of a round trip's
    CPU (docs/BENCHMARKS.md) and keeps the direct callback, which a separate callback thread would cost
    a thread hand-off per message. The same as pybind11's ``gil_scoped_acquire.inc_ref()``.
    """
    ident = threading.get_ident()
    if ident in _KEPT:
        return
    _KEPT.add(ident)
    import ctypes  # once per thread; not at import, which shared/ keeps short

    api = getattr(ctypes, "pythonapi", None)  # CPython only; elsewhere callbacks just pay the churn
    if api is not None:
        api.PyGILState_Ensure()


@dataclass(slots=True)
class Received:
    """One sample off the bus. ``msg`` is None when the payload was rejected (``reason`` says why);
    ``seq``/``k``/``epoch_ns`` come from the bus header (-1/-1/0 without one)."""

    suffix: str
    msg: Any
    seq: int
    k: int
    epoch_ns: int
    arrival_ns: int
    reason: str = ""


def _header(sample: Any) -> tuple[int, int, int]:
    """``(seq, k, epoch_ns)`` from a sample's bus header; ``(-1, -1, 0)`` without a well-formed one."""
    att = sample.attachment
    if att is not None:
        raw = att.to_bytes()
        if len(raw) == HEADER.size:
            seq, k, epoch = HEADER.unpack(raw)
            return seq, k, epoch
    return -1, -1, 0


# (suffix, decoded msg, put tick, the receiver's clock in sim seconds or None) -> reason, or None
Validator = Callable[[str, Any, int, float | None], str | None]


class Reader:
    """Subscriptions to a set of key suffixes.

    Without ``handler`` every sample is queued into :attr:`events` as ``(suffix, sample)`` and the owner
    decodes it in its own thread with :meth:`decode`. With ``handler``, ``handler(suffix, sample)`` runs
    directly on the zenoh network thread (no thread hop: the lowest latency; the handler must lock
    what it shares and must not raise).
    """

    def __init__(self, session: zenoh.Session, run_id: str, suffixes: Iterable[str] = (),
                 *, validator: Validator | None = None, events: queue.SimpleQueue[Any] | None = None,
                 handler: Callable[[str, Any], None] | None = None) -> None:
        self.session = session
        self.run_id = run_id
        self.events: queue.SimpleQueue[Any] = events if events is not None else queue.SimpleQueue()
        self.handler = handler
        self.validator = validator
        self._subs: dict[str, Any] = {}
        self._kinds: dict[str, str] = {}
        self.received = 0
        self.rejected = 0
        self.last_reject = ""
        for s in suffixes:
            self.subscribe(s)

    def subscribe(self, suffix: str) -> None:
        import zenoh

        if suffix in self._subs:
            return
        self._kinds[suffix] = kind_for_suffix(suffix)
        if self.handler is not None:
            handler = self.handler

            def on_sample(sample: Any, _s: str = suffix) -> None:
                keep_thread_state()
                handler(_s, sample)
        else:
            put = self.events.put

            def on_sample(sample: Any, _s: str = suffix) -> None:
                keep_thread_state()
                put((_s, sample))

        self._subs[suffix] = self.session.declare_subscriber(
            key(self.run_id, suffix), zenoh.handlers.Callback(on_sample, indirect=False))

    @property
    def kinds(self) -> set[str]:
        """The message kinds of its subscriptions (for :func:`shipsync.wire.contract.prepare`)."""
        return set(self._kinds.values())

    def decode(self, suffix: str, sample: Any, now_s: float | None = None, *, validate: bool = True) -> Received:
        """Decode a queued sample; never raises for bad payloads (they come back with ``msg=None``).
        ``now_s`` is the receiver's clock for the validator; ``validate=False`` leaves that to
        :meth:`screen` (lockstep validates a message when it steps on it)."""
        now = time.time_ns()
        self.received += 1
        seq, k, epoch = _header(sample)
        try:
            msg = self._payload(suffix, sample)
        except ContractError as exc:
            return self._reject(suffix, seq, k, epoch, now, str(exc))
        r = Received(suffix, msg, seq, k, epoch, now)
        return self.screen(r, now_s) if validate else r

    def screen(self, r: Received, now_s: float | None) -> Received:
        """Run the validator on a decoded sample, by the receiver's clock ``now_s``."""
        if self.validator is not None and r.msg is not None:
            why = self.validator(r.suffix, r.msg, r.k, now_s)
            if why:
                return self._reject(r.suffix, r.seq, r.k, r.epoch_ns, r.arrival_ns, f"{r.suffix}: {why}")
        return r

    def warm(self, suffix: str, sample: Any) -> None:
        """The path of :meth:`decode` on a sample it accepted before, for its effect on the caches only:
        nothing is counted and the validator's state is untouched (see ``ServiceLoop.warm``)."""
        _header(sample)
        msg = self._payload(suffix, sample)
        warm = getattr(self.validator, "warm", None)
        if warm is not None:
            warm(suffix, msg)

    def _payload(self, suffix: str, sample: Any) -> Any:
        """The decoded, finite message of a sample; :class:`ContractError` names what is wrong."""
        kind = self._kinds.get(suffix) or kind_for_suffix(suffix)
        msg = decode(kind, sample.payload.to_bytes())
        if kind != POSE_KIND and not finite(msg):
            raise ContractError(f"{suffix}: non-finite value in {kind}")
        return msg

    def _reject(self, suffix: str, seq: int, k: int, epoch: int, now: int, reason: str) -> Received:
        self.rejected += 1
        self.last_reject = reason
        return Received(suffix, None, seq, k, epoch, now, reason)

    def close(self) -> None:
        for sub in self._subs.values():
            sub.undeclare()
        self._subs.clear()


class BystanderClock:
    """The own clock of a reader that steps no ticks (the launcher's), by which its validator judges stamps
    as the services judge theirs (docs/FAULTS.md): in lockstep the newest tick it has read on
    ``clock/tick``; in real time the sim time at which a sample *arrived* (wall clock since the run's epoch,
    times ``speed``: a reader that drains a queue lags by design, and its lag is not the sender's fault),
    the epoch taken from the first header that carries one. The sender's stamp and the header's put tick
    are never its clock. None until it has either (then there is nothing of its own to judge by)."""

    def __init__(self, dt: float, *, lockstep: bool, speed: float = 1.0) -> None:
        self.dt, self.lockstep, self.speed = dt, lockstep, speed
        self.k: int | None = None   # lockstep: the newest tick read
        self.epoch_ns = 0           # real time: the run's epoch

    def saw_tick(self, msg: Any) -> None:
        """A validated ``Tick``: lockstep's clock moves on to it (never back)."""
        if self.k is None or msg.k > self.k:
            self.k = msg.k

    def now_s(self, r: Received, arrival_ns: int) -> float | None:
        """The clock for the sample ``r`` that arrived at ``arrival_ns`` (wall clock)."""
        if self.lockstep:
            return None if self.k is None else self.k * self.dt
        if not self.epoch_ns and r.epoch_ns:
            self.epoch_ns = r.epoch_ns
        if not self.epoch_ns:
            return None
        return max(0.0, (arrival_ns - self.epoch_ns) * 1e-9 * self.speed)


# --------------------------------------------------------------------------------------------
# liveliness
# --------------------------------------------------------------------------------------------

def declare_alive(session: zenoh.Session, run_id: str, service: str) -> Any:
    """The liveliness token ``alive/{service}``; it vanishes when the session closes or the process dies."""
    return session.liveliness().declare_token(key(run_id, ALIVE.format(service=service)))


class AliveWatcher:
    """Which services of a run hold a liveliness token, kept current from the zenoh thread.

    ``on_change(service, alive)`` (optional) is called on the network thread; keep it short.
    """

    def __init__(self, session: zenoh.Session, run_id: str,
                 on_change: Callable[[str, bool], None] | None = None) -> None:
        import zenoh

        self._prefix = key(run_id, "alive/")
        self._lock = threading.Condition()
        self.alive: set[str] = set()
        self.ever: set[str] = set()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(
            key(run_id, "alive/*"), zenoh.handlers.Callback(self._on_sample, indirect=False), history=True)

    def _on_sample(self, sample: Any) -> None:
        import zenoh

        name = str(sample.key_expr)[len(self._prefix):]
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if up:
                self.alive.add(name)
                self.ever.add(name)
            else:
                self.alive.discard(name)
            self._lock.notify_all()
        if self._on_change is not None:
            self._on_change(name, up)

    def snapshot(self) -> set[str]:
        with self._lock:
            return set(self.alive)

    def wait_for(self, services: Iterable[str], timeout: float,
                 should_stop: Callable[[], bool] | None = None) -> set[str]:
        """Block until every service is alive (or ``timeout``); returns the ones still missing."""
        want = set(services)
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                missing = want - self.alive
                left = deadline - time.monotonic()
                if not missing or left <= 0 or (should_stop is not None and should_stop()):
                    return missing
                self._lock.wait(min(left, 0.05))

    def close(self) -> None:
        self._sub.undeclare()
