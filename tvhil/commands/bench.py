"""`tvhil bench [--quick] [--json FILE [--docs PAGE.md]]`: every benchmark in one run, each figure beside its
baseline. Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable

from tvhil.commands.common import output_file, write_json


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil bench``."""
    parser.add_argument("--quick", action="store_true",
                        help="only the summary's sections, shorter runs (a smoke run under 2 minutes, figures noisier)")
    parser.add_argument("--json", type=output_file, default=None, metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--only", default=None, metavar="SECTION", help="run one section: plant, controller, mpc, codec, link, realtime, telemetry, replay, sweep")
    parser.add_argument("--docs", type=Path, default=None, metavar="PAGE.md",
                        help="write the summary and the key figures into PAGE.md between its "
                             "'<!-- tvhil bench: begin -->' and '<!-- tvhil bench: end -->' lines (after the run; "
                             "needs --json: the page is rendered from the JSON kept beside it)")
    parser.add_argument("--from-json", type=Path, default=None, metavar="FILE",
                        help="with --docs: render FILE (an earlier tvhil bench --json) into the page; runs nothing")
    parser.set_defaults(func=run)


def _controller_section(quick: bool) -> dict[str, Any]:
    from tvhil.lab.bench import controller as control_bench

    return control_bench.run_all(quick=quick)


def _mpc_section(quick: bool) -> dict[str, Any]:
    """MPC update + solve vs N over the maneuver suite on the plant (the target) and the linear stress stream;
    ``quick``: N = 20 on the maneuver stream only (the summary's row), 2,000 cycles, one run."""
    from tvhil.lab.bench.mpc_stream import make_maneuver_stream
    from tvhil.lab.bench import mpc as bench_mpc

    if not quick:
        return bench_mpc.run_all(quick=False, maneuvers=make_maneuver_stream)
    from tvhil.control.config import load_controller_config
    from tvhil.config.vehicle import load_vehicle

    p, n = load_vehicle(), 2000
    return {"maneuvers": bench_mpc.bench_mpc(p, load_controller_config(), horizons=(20,), n_cycles=n, repeats=1,
                                             stream=make_maneuver_stream(p)), "cycles": n}


def _codec_section(quick: bool) -> dict[str, Any]:
    from tvhil.lab.bench.codec import benchmark_codec

    return benchmark_codec(n=2000 if quick else 20000)


def _link_section(quick: bool) -> dict[str, Any]:
    """Lockstep over the bus (issue 10): simulated s per wall s, batch (no bus) vs one process vs two processes;
    ``quick``: two processes only (the summary's row), one 5 s run."""
    from tvhil.lab.bench import link as bench_link

    if not quick:
        return bench_link.bench_link_section(False)
    why = bench_link.netns_unavailable()
    return {"two_processes_udp_multicast": {"skipped": why} if why else bench_link.lockstep_two_processes(5.0, 1),
            "target": f"two processes {bench_link.TARGETS['lockstep_two_processes_x_realtime']}"}


def _realtime_section(quick: bool) -> dict[str, Any]:
    """Real-time loops at 100 Hz and 1 kHz between two processes under both policies, each against a bare
    process's late wake-ups (issue 20): latency, misses, CPU."""
    from tvhil.lab.bench.link import bench_realtime_section

    return bench_realtime_section(quick)


def _replay_section(quick: bool) -> dict[str, Any]:
    """Offline replay of the real 60 s RAV4 log, its decoding against cantools alone (issue 7), and ``tvhil replay``
    as a fresh process against the bare python-can + cantools loop, start-up included (issue 18)."""
    from tvhil.lab.bench.replay import replay_benchmark

    return replay_benchmark(quick=quick)


def _sweep_section(quick: bool) -> dict[str, Any]:
    """A 40-case sweep of 10 s maneuvers (10 with --quick): cases/s and cases/s/core, local pool and Ray."""
    from tvhil.lab.bench import sweep

    return sweep.run(quick)


def _plant_section(quick: bool) -> dict[str, Any]:
    from tvhil.lab.bench import plant

    return plant.run(quick)


def _telemetry_section(quick: bool) -> dict[str, Any]:
    from tvhil.lab.bench import telemetry

    return telemetry.run(quick)


SECTIONS: dict[str, Callable[[bool], dict[str, Any]]] = {
    "plant": _plant_section,
    "controller": _controller_section,
    "mpc": _mpc_section,
    "codec": _codec_section,
    "link": _link_section,
    "realtime": _realtime_section,
    "telemetry": _telemetry_section,
    "replay": _replay_section,
    "sweep": _sweep_section,
}


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _render_from_json(args: argparse.Namespace) -> int:
    """``--from-json FILE --docs PAGE``: the page's bench block rendered from FILE; nothing is run."""
    import json

    from tvhil.errors import TvhilError, UsageError
    from tvhil.lab.bench import docs_page

    if args.docs is None:
        raise UsageError("--from-json needs --docs PAGE.md (the page to render the figures into)")
    given = [o for o, v in (("--quick", args.quick), ("--only", args.only), ("--json", args.json)) if v]
    if given:
        raise UsageError(f"--from-json runs nothing: {', '.join(given)} does not apply")
    try:
        results = json.loads(args.from_json.read_text())
    except OSError as exc:
        raise UsageError(f"--from-json {args.from_json}: cannot read: {exc.strerror}") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise TvhilError(f"--from-json {args.from_json}: not JSON ({exc})") from None
    docs_page.check_bench_results(results, str(args.from_json))
    docs_page.write_bench_block(args.docs, results)
    print(f"tvhil bench: {args.docs}: figures of {args.from_json} written between its markers", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    """Run the sections (progress on stderr), then print the summary and every section's figures."""
    from tvhil.lab.bench.summary import QUICK_SECTIONS, format_summary, summary_rows
    from tvhil.errors import UsageError

    if args.from_json is not None:
        return _render_from_json(args)
    names = section_names(args.only, args.quick)
    for n in names:
        if n not in SECTIONS:
            raise UsageError(f"unknown section {n!r}; known: {', '.join(SECTIONS)}")
    if args.docs is not None:  # before any work: a page without its markers must not cost a whole run
        from tvhil.lab.bench import docs_page

        if args.json is None:
            raise UsageError("--docs needs --json FILE: the page's figures are rendered from a JSON kept beside it "
                             "(docs/figures/bench.json for docs/speed.md)")
        docs_page.replace_block(docs_page.read_page(args.docs), docs_page.BENCH, "", str(args.docs))
    from tvhil.lab.bench.machine_probe import (
        StealMeter, describe_realtime_settings, machine_facts, machine_summary, python_reference_us,
    )

    started_utc = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t_start = time.perf_counter()
    machine = {**machine_facts(), **machine_summary()}
    sections: dict[str, Any] = {}
    for k, name in enumerate(names, 1):
        print(f"tvhil bench: {name} ({k}/{len(names)}) ...", file=sys.stderr, flush=True)
        reference_us = python_reference_us(repeats=5, number=1000)  # the CPU-bound rows' baseline, right before
        steal = StealMeter()
        t0 = time.perf_counter()
        try:
            sections[name] = SECTIONS[name](args.quick)
        except ImportError as exc:
            sections[name] = {"skipped": f"not available: {exc}"}
        if isinstance(sections[name], dict):
            sections[name]["python_reference_us"] = reference_us
            sections[name]["wall_s"] = time.perf_counter() - t0
            stolen = steal.percent()
            if stolen is not None:
                sections[name]["cpu_steal_pct"] = stolen  # the hypervisor's share while this section ran
    summary = summary_rows(sections)
    results: dict[str, Any] = {
        "machine": machine,
        "run": {"quick": args.quick, "sections": names, "quick_sections": list(QUICK_SECTIONS),
                "wall_s": time.perf_counter() - t_start, "started_utc": started_utc},
        "summary": summary, **sections,
    }
    m = machine
    print(f"== machine: {m['cpu_count']} x {m['cpu_model']}, Python {m['python']}, {m['platform']}, "
          f"load average {' '.join(f'{x:.2f}' for x in m['load_average'])}, "
          f"{m['python_reference']} {m['python_reference_us']:.1f} us (interpreter speed; ~10 us on a 4 GHz core); "
          f"{len(names)} sections in {results['run']['wall_s']:.0f} s{' (--quick)' if args.quick else ''}")
    print(f"== kernel: {describe_realtime_settings(m['realtime_settings'])}")
    print("== summary (figure, its baseline from this run, the target)")
    for line in format_summary(summary):
        print(line)
    for name in names:
        print(f"== {name}")
        for key, value in _flatten(sections[name]):
            print(f"  {key:48s} {_fmt(value)}")
    write_json(args.json, results)
    if args.docs is not None:  # after the JSON: a page that fails to be written loses no figure
        from tvhil.lab.bench import docs_page

        docs_page.write_bench_block(args.docs, results)
        print(f"tvhil bench: {args.docs}: figures written between its markers", file=sys.stderr)
    return 0


def section_names(only: str | None, quick: bool) -> list[str]:
    """The sections a run covers: ``only``, else the summary's with ``quick``, else all."""
    from tvhil.lab.bench.summary import QUICK_SECTIONS

    if only is not None:
        return [only]
    return list(QUICK_SECTIONS) if quick else list(SECTIONS)


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(_flatten(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", v))
    return out
