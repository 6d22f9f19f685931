"""Run each notebook top to bottom at FULL size and time it (issue 6: under 3 minutes).

Each notebook runs with nbclient in a fresh ``python3`` kernel, in a temporary working
directory, with ``JAXFLEX_NOTEBOOK_SMALL=0`` (the full study, not the CI size). By
default jaxflex's persistent compilation cache is pointed at a fresh empty folder, so
the times include every compile, as on a newcomer's first run; ``--warm-cache`` keeps
the user's cache (the second run of a notebook).

Example::

    python benchmarks/time_notebooks.py --json nb_times.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
NOTEBOOKS = HERE.parent / "notebooks"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*", help="notebook stems (default: all)")
    ap.add_argument("--small", action="store_true", help="the CI size instead of full size")
    ap.add_argument("--warm-cache", action="store_true",
                    help="use the existing compilation cache (default: a fresh one)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args(argv)

    import nbclient
    import nbformat

    sys.path.insert(0, str(HERE))
    from bench_throughput import machine_info

    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    if args.names:
        paths = [p for p in paths if p.stem in args.names]
    out = {"machine": machine_info(), "small": args.small, "results": []}
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        with tempfile.TemporaryDirectory() as work:
            env = {"JAXFLEX_NOTEBOOK_SMALL": "1" if args.small else "0"}
            if not args.warm_cache:
                env["JAXFLEX_CACHE_DIR"] = str(Path(work) / "xla-cache")
            saved = {k: os.environ.get(k) for k in env}
            os.environ.update(env)  # the kernel inherits this process's environment
            t0 = time.perf_counter()
            error = None
            try:
                nbclient.NotebookClient(nb, timeout=1800, kernel_name="python3",
                                        resources={"metadata": {"path": work}}).execute()
            except Exception as exc:  # report and go on with the next notebook
                error = f"{type(exc).__name__}: {str(exc)[:500]}"
            wall = time.perf_counter() - t0
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        rec = {"notebook": path.stem, "wall_s": wall, "error": error}
        out["results"].append(rec)
        print(f"{path.stem:22s} {wall:7.1f} s  {'OK' if error is None else error}", flush=True)
    out["uptime_end"] = machine_info()["uptime"]
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0 if all(r["error"] is None for r in out["results"]) else 1


if __name__ == "__main__":
    sys.exit(main())
