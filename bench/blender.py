"""Blender add-on: how fast a 10-key (9-pair) in-between fills the timeline, and how long the
UI is blocked while it streams.

    python bench/blender.py                       # dataset-1 index /tmp/split3/d1.dmgidx
    python bench/blender.py --index d1.dmgidx --repeats 5

A ``dmg-server`` runs here on the index (2 workers); Blender (``bpy`` as a module) runs the
add-on in a subprocess (``tests/blender_addon_check.py``, step ``modal``): keys are every
N-th frame of the longest Bandai dataset-1 walk, imported with Blender's BVH importer, and
the modal operator's loop runs without a window (a timer tick every 10 ms runs one
``InbetweenJob.step`` with the operator's 20 ms budget). Figures per run:

- ``fill``: from sending the request to the last pair written into the action (target
  <= 0.5 s);
- ``longest step``: the longest main-thread tick, i.e. the longest the UI is blocked
  (target <= 50 ms);
- ``main thread``: the ticks' total work (writing the pairs into the action);
- ``server``: the server's compute time for the call (its summary); ``fill - server`` is
  the add-on's latency beyond the server's work in the same call (the fill target depends on
  the server's speed, which on a shared machine varies several-fold from run to run);
- ``client``: the Python client's time to receive the same request's last pair, measured
  right after (the baseline: the server's work and the network); ``fill - client`` is the
  add-on's own cost.

Targets: issue #11 ("Blender: ... fills the timeline within 0.5 s, and Blender's UI never
blocks for more than 50 ms while it streams").
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `bench._machine` when run as `python bench/blender.py`

from PIL import Image  # noqa: E402

from bench._machine import print_machine  # noqa: E402
from dmg.io import read_bvh  # noqa: E402
from dmg.io.atomic import atomic_path  # noqa: E402
from dmg.v1 import dmg_pb2 as pb  # noqa: E402
from dmg_clients.client import DmgClient, PairEvent  # noqa: E402
from dmg_server.service import _running_server  # noqa: E402

DEFAULT_INDEX = Path("/tmp/split3/d1.dmgidx")


def _shared_data() -> Path:
    env = os.environ.get("DMG_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def _stage_addon(dest: Path) -> None:
    spec = importlib.util.spec_from_file_location("dmg_blender_build",
                                                  REPO / "clients" / "blender" / "build.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.stage(dest)


def _longest_walk(folder: Path) -> tuple[Path, int]:
    best, frames = None, 0
    for path in sorted(folder.glob("dataset-1_walk_*.bvh")):
        n = read_bvh(path).num_frames
        if n > frames:
            best, frames = path, n
    if best is None:
        raise SystemExit(f"no dataset-1 walk clips under {folder}")
    return best, frames


def _client_time(port: int, request: pb.SynthesizeRequest) -> float:
    with DmgClient(f"127.0.0.1:{port}", timeout=120) as c:
        t0 = time.perf_counter()
        last = t0
        for ev in c.synthesize_request(request):
            if isinstance(ev, PairEvent):
                last = time.perf_counter()
    return last - t0


def _picture(cfg: dict, out: Path, path: Path) -> None:
    """Render the README's picture with Blender's Workbench engine, saved as a small
    palette PNG (written atomically)."""
    cfg = dict(cfg, every=60, keys=5, steps=["inbetween", "render"],
               picture=str(out / "picture.png"))
    (out / "picture.json").write_text(json.dumps(cfg))
    r = subprocess.run([sys.executable, str(REPO / "tests" / "blender_addon_check.py"),
                        str(out / "picture.json"), str(out / "picture_report.json")],
                       capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        raise SystemExit(f"Blender render failed:\n{r.stderr[-3000:]}")
    rendered = Image.open(out / "picture.png").convert("RGBA")
    img = Image.new("RGBA", rendered.size, "white")  # the render's background is transparent
    img.alpha_composite(rendered)
    img = img.convert("RGB").quantize(colors=64)
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG", optimize=True)
    print(f"picture: {path} ({path.stat().st_size // 1024} KiB)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--index", type=Path, default=DEFAULT_INDEX)
    p.add_argument("--repeats", type=int, default=5, help="timed runs after one warm-up")
    p.add_argument("--keys", type=int, default=10)
    p.add_argument("--picture", type=Path, default=None,
                   help="also render the in-betweened armature (5 keys, 2 s apart) to this PNG")
    args = p.parse_args(argv)
    if not args.index.is_file():
        raise SystemExit(f"index not found: {args.index} (dmg index build "
                         "../shared/data/bandai-namco-1 -o d1.dmgidx)")
    print_machine()
    clip, frames = _longest_walk(_shared_data() / "bandai-namco-1" / "data")
    every = min(60, (frames - 1) // (args.keys - 1))
    print(f"keys: {args.keys} every {every} frames of {clip.name} ({frames} frames), "
          f"index {args.index}")
    with tempfile.TemporaryDirectory() as tmp, _running_server(args.index, workers=2) as rs:
        out = Path(tmp)
        _stage_addon(out / "addon")
        cfg = {"addon_parent": str(out / "addon"), "bvh": str(clip), "every": every,
               "keys": args.keys, "server": f"127.0.0.1:{rs.port}", "out_dir": str(out),
               "steps": ["modal"] * (1 + args.repeats)}
        # Replays: the whole stream received first, then written (the add-on's own cost).
        cfg["steps"] += ["replay"] * 3
        (out / "cfg.json").write_text(json.dumps(cfg))
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, str(REPO / "tests" / "blender_addon_check.py"),
                            str(out / "cfg.json"), str(out / "report.json")],
                           capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            raise SystemExit(f"Blender failed:\n{r.stderr[-3000:]}")
        wall = time.perf_counter() - t0
        rep = json.loads((out / "report.json").read_text())
        runs = rep["steps"]["modal"]
        clients = [_client_time(rs.port, pb.SynthesizeRequest.FromString(
            (out / f"modal{i}.request.bin").read_bytes())) for i in range(len(runs))]
        if args.picture is not None:
            _picture(cfg, out, args.picture.resolve())
    print(f"Blender session: {wall:.1f} s for {len(runs)} runs (import, keys, in-betweens)")
    print(f"{'run':>8} {'pairs':>5} {'fill s':>7} {'longest step ms':>15} {'ticks':>5} "
          f"{'main thread ms':>14} {'server s':>8} {'client s':>8} {'fill-client ms':>14}")
    for i, (run, cl) in enumerate(zip(runs, clients, strict=True)):
        tag = "warm-up" if i == 0 else str(i)
        assert not run["error"], run["error"]
        print(f"{tag:>8} {run['pairs']:>5} {run['fill_s']:>7.3f} "
              f"{run['longest_step_s'] * 1e3:>15.1f} {run['ticks']:>5} "
              f"{run['busy_s'] * 1e3:>14.1f} {run['server_compute_s'] or 0:>8.3f} {cl:>8.3f} "
              f"{(run['fill_s'] - cl) * 1e3:>14.1f}")
    timed = runs[1:]
    fill = [r["fill_s"] for r in timed]
    step = [r["longest_step_s"] for r in timed]
    over = [r["fill_s"] - c for r, c in zip(timed, clients[1:], strict=True)]
    print(f"fill: median {statistics.median(fill):.3f} s, max {max(fill):.3f} s "
          f"(target <= 0.5 s): {'met' if max(fill) <= 0.5 else 'NOT met'}")
    print(f"longest main-thread step: max {max(step) * 1e3:.1f} ms over {len(timed)} runs, "
          f"warm-up included {max(r['longest_step_s'] for r in runs) * 1e3:.1f} ms "
          f"(target <= 50 ms): {'met' if max(step) <= 0.05 else 'NOT met'}")
    for r in rep["steps"]["replay"]:
        assert not r["error"], r["error"]
    replays = rep["steps"]["replay"]
    totals = ", ".join(f"{r['total_s'] * 1e3:.0f}" for r in replays)
    per_pair = statistics.median(r["total_s"] for r in replays) / replays[0]["pairs"]
    longest = max(r["longest_step_s"] for r in replays)
    print(f"replay (whole stream queued, then written by the timer steps): {totals} ms for "
          f"{replays[0]['pairs']} pairs, median {per_pair * 1e3:.1f} ms per pair; longest "
          f"step {longest * 1e3:.1f} ms")
    late = [r["fill_s"] - (r["server_compute_s"] or 0.0) for r in timed]
    print(f"fill - server compute (same call: the add-on's latency after the server's work): "
          f"median {statistics.median(late) * 1e3:.1f} ms, max {max(late) * 1e3:.1f} ms")
    print(f"add-on's own cost (fill - client): median {statistics.median(over) * 1e3:.1f} ms; "
          f"main-thread work per pair: median "
          f"{statistics.median(r['busy_s'] / r['pairs'] for r in timed) * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
