"""``shipsync info`` and ``shipsync recover``: look into a recording, salvage a broken one.

``info RUN.mcap [--json] [--verify]``: run, scenario, duration, channels with counts, rates and the
sequence audit, schemas, attachments. It reads the summary only; ``--verify`` also reads every message
(CRCs checked) and recomputes counts and the audit from the messages.

``info DIR``: a run folder whose logger was restarted holds segments, ``run.mcap``, ``run-1.mcap`` …
(:func:`shipsync.log.mcaplog.segments`): each is summarized, then the run as a whole: per channel the
messages of every segment, those missing within them (their audits) and those lost between two segments
(the logger's downtime: from the last sequence number of one to the first of the next).

``recover BROKEN.mcap -o FIXED.mcap``: one non-seeking pass that keeps every complete message of a file
whose writer was killed, and writes a finished file (see :func:`shipsync.log.mcaplog.recover_file`).
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shipsync.errors import UserError
from shipsync.log import mcaplog

# --------------------------------------------------------------------------------------------
# info
# --------------------------------------------------------------------------------------------

def add_info_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, metavar="RUN.mcap",
                        help="recording to summarize, or a run folder (all its segments)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--verify", action="store_true",
                        help="read every message (CRCs checked) and recompute counts and the audit")


def summarize(path: Path, *, verify: bool = False) -> dict[str, Any]:
    """Everything ``shipsync info`` shows, as a JSON-ready dict."""
    with mcaplog.open_recording(path) as rec:
        duration = (rec.end_ns - rec.start_ns) / 1e9 if rec.message_count else 0.0
        audit = rec.audit() or {}
        chunks = rec.summary.chunk_indexes
        channels = []
        for c in rec.channels.values():
            a = audit.get(c.suffix, {})
            channels.append({
                "topic": c.topic, "suffix": c.suffix, "kind": c.kind, "schema": c.schema_name,
                "encoding": c.message_encoding, "count": c.count,
                "rate_hz": c.count / duration if duration > 0 else 0.0,
                "missing": a.get("missing"), "gaps": a.get("gaps"), "duplicates": a.get("duplicates"),
                "late": a.get("late"), "restarts": a.get("restarts"), "undecodable": a.get("undecodable"),
                "first_seq": a.get("first"), "last_seq": a.get("last"),
            })
        legacy = rec.legacy_wall_time
        sim_span = _legacy_sim_span(rec) if legacy else ((rec.start_ns / 1e9, rec.end_ns / 1e9)
                                                          if rec.message_count else None)
        out: dict[str, Any] = {
            "file": str(path), "size_bytes": rec.size, "library": rec.header.library,
            "run": rec.run, "status": rec.audit_status(), "recovered": rec.metadata.get(mcaplog.META_RECOVERED),
            "start_ns": rec.start_ns, "end_ns": rec.end_ns, "duration_s": duration,
            # log time is sim time (epoch 0) except in the old layout, whose sim span is read from the stamps
            "log_time": "wall clock (old layout)" if legacy else "sim time, epoch 0",
            "sim_start_s": sim_span[0] if sim_span else None, "sim_end_s": sim_span[1] if sim_span else None,
            "sim_span_s": sim_span[1] - sim_span[0] if sim_span else 0.0,
            # bus messages; the display channels (Foxglove's, outside the bus) are counted apart
            "messages": sum(c.count for c in rec.channels.values() if c.bus),
            "display_messages": sum(c.count for c in rec.channels.values() if not c.bus),
            "chunks": len(chunks),
            "compression": sorted({c.compression or "none" for c in chunks}),
            "channels": channels,
            "schemas": [{"id": s.id, "name": s.name, "encoding": s.encoding, "bytes": len(s.data)}
                        for s in rec.summary.schemas.values()],
            "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": a.data_size}
                            for a in rec.summary.attachment_indexes],
            "audited": bool(audit),
            "sequence_missing": sum(a.get("missing", 0) for a in audit.values()),
        }
        if verify:
            out["verify"] = _verify(rec)
    return out


def _legacy_sim_span(rec: mcaplog.Recording) -> tuple[float, float] | None:
    """Sim time span of an old-layout recording: its publish times are the stamps (0 = none)."""
    stamps = [pt for _c, _s, _d, _lt, pt in rec.iter_raw() if pt > 0]
    return (min(stamps) / 1e9, max(stamps) / 1e9) if stamps else None


def _verify(rec: mcaplog.Recording) -> dict[str, Any]:
    from shipsync.log import foxglove
    from shipsync.wire import contract

    counts: dict[str, int] = {}
    audits: dict[str, mcaplog.SeqAudit] = {}
    undecodable: dict[str, int] = {}
    parsers: dict[str, Any] = {}
    n = 0
    last = -1
    ordered = True
    # the sequence numbers live in the MCAP records, which LoggedMessage leaves out: read them raw
    for cid, seq, data, lt, _pt in rec.iter_raw():
        n += 1
        ch = rec.channels[cid]
        counts[ch.suffix] = counts.get(ch.suffix, 0) + 1
        if ch.kind:
            parser = parsers.get(ch.kind)
            if parser is None:
                cls = foxglove.proto_class(ch.kind) if ch.kind in foxglove.KINDS else contract.proto_class(ch.kind)
                parser = parsers[ch.kind] = cls().ParseFromString
            try:
                parser(data)
            except Exception:  # protobuf's DecodeError and, on some inputs, other errors: all mean "does not decode"
                undecodable[ch.suffix] = undecodable.get(ch.suffix, 0) + 1
        if seq:
            audits.setdefault(ch.suffix, mcaplog.SeqAudit()).add(seq)
        if lt < last:
            ordered = False
        last = lt
    problems = []
    if n != rec.message_count:
        problems.append(f"summary says {rec.message_count} messages, the file holds {n}")
    for c in rec.channels.values():
        if counts.get(c.suffix, 0) != c.count:
            problems.append(f"{c.suffix}: summary says {c.count} messages, the file holds {counts.get(c.suffix, 0)}")
    stored = rec.audit() or {}
    for suffix, a in audits.items():
        got = a.as_dict()
        want = stored.get(suffix)
        if want is not None and (got["missing"], got["duplicates"]) != (want["missing"], want["duplicates"]):
            problems.append(f"{suffix}: audit says missing={want['missing']} duplicates={want['duplicates']}, "
                            f"messages give missing={got['missing']} duplicates={got['duplicates']}")
    return {"messages": n, "log_time_ordered": ordered, "undecodable": undecodable, "ok": not problems,
            "problems": problems}


def _fmt_time(ns: int, time_base: str) -> str:
    if time_base == "wall":
        return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds")
    return f"{ns / 1e9:.3f} s"


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def _print_info(s: dict[str, Any]) -> None:
    run = s["run"]
    tb = run.get("time_base", "")
    p = print
    p(f"file        {s['file']} ({_human_bytes(s['size_bytes'])}, written by {s['library']})")
    if run:
        p(f"run         {run.get('run_id', '?')}   writer {run.get('writer', '?')}   time base {tb or '?'}")
        p(f"scenario    {run.get('scenario_name') or '-'} (seed {run.get('seed', '?')})"
          f"   {run.get('scenario_path') or ''}".rstrip())
        if run.get("git_commit"):
            dirty = " (uncommitted changes)" if run.get("git_dirty") == "true" else ""
            p(f"git         {run['git_commit']}{dirty}")
    if s["sim_start_s"] is not None:
        p(f"sim time    {s['sim_start_s']:.3f} s → {s['sim_end_s']:.3f} s   span {s['sim_span_s']:.3f} s")
    if s["messages"] and tb == "wall":
        p(f"wall time   {_fmt_time(s['start_ns'], tb)} → {_fmt_time(s['end_ns'], tb)}"
          f"   duration {s['duration_s']:.3f} s (log times of the old layout are wall clock)")
    display = f", and {s['display_messages']} on the display channels" if s.get("display_messages") else ""
    p(f"messages    {s['messages']} on {len(s['channels'])} channels in {s['chunks']} chunks "
      f"({', '.join(s['compression']) or 'none'}){display}")
    st = s["status"]
    if st:
        p(f"closed      {st.get('status', '?')}   received {st.get('received', '?')}   "
          f"undecodable {st.get('undecodable', '?')}   unknown keys {st.get('unknown_keys', '?')}")
    if s["recovered"]:
        r = s["recovered"]
        p(f"recovered   from {r.get('source')}: {r.get('messages')} messages, {r.get('bad_chunks')} bad chunks, "
          f"{r.get('reason')}")
    if not s["audited"]:
        p("audit       none in this file (no sequence audit recorded)")
    else:
        p(f"audit       {s['sequence_missing']} sequence numbers missing in total")
    rows = [("channel", "kind", "count", "rate Hz", "missing", "gaps", "dup", "late", "restart", "bad")]
    for c in s["channels"]:
        def v(x: Any) -> str:
            return "-" if x is None else str(x)
        rows.append((c["suffix"], c["kind"] or "(raw)", str(c["count"]), f"{c['rate_hz']:.2f}", v(c["missing"]),
                     v(c["gaps"]), v(c["duplicates"]), v(c["late"]), v(c["restarts"]), v(c["undecodable"])))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        p("  " + "  ".join(x.ljust(w) if i < 2 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths, strict=True))))
    p("schemas")
    for sc in s["schemas"]:
        p(f"  {sc['id']:>3}  {sc['name']}  ({sc['encoding']}, {sc['bytes']} bytes)")
    if s["attachments"]:
        p("attachments")
        for a in s["attachments"]:
            p(f"  {a['name']}  ({a['media_type']}, {a['bytes']} bytes)")
    if "verify" in s:
        ver = s["verify"]
        bad = sum(ver["undecodable"].values())
        p(f"verify      {'ok' if ver['ok'] else 'FAILED'}: {ver['messages']} messages read, CRCs checked, "
          f"{bad} do not decode, log time {'in file order' if ver['log_time_ordered'] else 'not in file order'}")
        for prob in ver["problems"]:
            p(f"  {prob}")


def summarize_run(folder: Path, *, verify: bool = False) -> dict[str, Any]:
    """A run folder's segments (see the module docstring): each one's summary and the whole run's per channel
    ``count``, ``missing`` (within segments) and ``lost_between`` (between them)."""
    paths = mcaplog.segments(folder)
    if not paths:
        raise UserError(f"{folder}: no run.mcap in this folder")
    segs = [summarize(p, verify=verify) for p in paths]
    channels: dict[str, dict[str, Any]] = {}
    for seg in segs:
        for c in seg["channels"]:
            t = channels.setdefault(c["suffix"], {"count": 0, "missing": 0, "lost_between": 0, "segments": 0,
                                                  "last_seq": None})
            first, prev = c["first_seq"], t["last_seq"]
            if first is not None and prev is not None and first > prev + 1:  # lower: its publisher restarted
                t["lost_between"] += first - prev - 1
            t["count"] += c["count"]
            t["missing"] += c["missing"] or 0
            t["segments"] += 1
            t["last_seq"] = c["last_seq"] if c["last_seq"] is not None else prev
    return {"folder": str(folder), "segments": segs, "channels": channels,
            "messages": sum(s["messages"] for s in segs),
            "missing": sum(c["missing"] for c in channels.values()),
            "lost_between": sum(c["lost_between"] for c in channels.values())}


def _print_run(r: dict[str, Any]) -> None:
    for seg in r["segments"]:
        _print_info(seg)
        print()
    segs = r["segments"]
    print(f"run         {r['folder']}: {len(segs)} segments ({', '.join(Path(s['file']).name for s in segs)}), "
          f"{r['messages']} messages, {r['missing']} missing within segments, {r['lost_between']} lost between "
          f"them (logger downtime)")
    rows = [("channel", "count", "segments", "missing", "lost between")]
    rows += [(k, str(c["count"]), str(c["segments"]), str(c["missing"]), str(c["lost_between"]))
             for k, c in sorted(r["channels"].items())]
    widths = [max(len(x[i]) for x in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  " + "  ".join(x.ljust(w) if i == 0 else x.rjust(w)
                               for i, (x, w) in enumerate(zip(row, widths, strict=True))))


def run_info(args: argparse.Namespace) -> int:
    if args.path.is_dir():
        r = summarize_run(args.path, verify=args.verify)
        if args.json:
            json.dump(r, sys.stdout, indent=2)
            sys.stdout.write("\n")
        else:
            _print_run(r)
        return 0 if all(seg.get("verify", {"ok": True})["ok"] for seg in r["segments"]) else 1
    s = summarize(args.path, verify=args.verify)
    if args.json:
        json.dump(s, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        _print_info(s)
    return 0 if s.get("verify", {"ok": True})["ok"] else 1


# --------------------------------------------------------------------------------------------
# recover
# --------------------------------------------------------------------------------------------

def add_recover_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, metavar="BROKEN.mcap", help="file whose writer died")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="FIXED.mcap",
                        help="where to write the salvaged, finished file")
    parser.add_argument("--force", action="store_true",
                        help="replace the output if it exists (only once the salvage succeeded)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run_recover(args: argparse.Namespace) -> int:
    from shipsync.log.outputs import refuse_existing, replaced_when_done

    if args.output.resolve() == args.path.resolve():
        raise UserError(f"-o {args.output}: would overwrite the file being salvaged")
    refuse_existing(args.output, args.force, "-o")
    # written beside the target, renamed over it only once the salvage succeeded
    with replaced_when_done(args.output) as partial:
        rep = mcaplog.recover_file(args.path, partial)
    rep.output = str(args.output)
    if args.json:
        json.dump(rep.as_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    span = (rep.last_ns - rep.first_ns) / 1e9 if rep.messages else 0.0
    print(f"salvaged {rep.messages} messages on {rep.channels} channels ({span:.3f} s) from {rep.chunks} chunks"
          f"{f', skipped {rep.bad_chunks} bad chunks' if rep.bad_chunks else ''}"
          f"{f', {rep.orphaned} messages without channel' if rep.orphaned else ''}")
    print(f"read {rep.stopped_at} of {rep.source_size} bytes: {rep.reason}")
    print(f"wrote {rep.output}")
    return 0
