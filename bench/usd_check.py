"""USD export figures for a synthesized in-between: what the tests assert, as numbers.

    python bench/usd_check.py                 # dataset-1 walks, keys every 1 s of a held-out walk
    python bench/usd_check.py --no-blender

Synthesizes an in-between (a few dataset-1 walks indexed, keys from a held-out walk), then for
Y-up/Z-up x metres/centimetres x .usda/.usdc prints the largest difference between the joint
world positions UsdSkel evaluates (``UsdSkel.Cache`` skeleton query) and dmg's FK, the
topology check and OpenUSD's validator findings; then imports the .usdc into Blender
(``bpy``, in a subprocess running ``tests/blender_check.py``) and prints the largest bone-head
difference and the frame rate before and after the README's workaround.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dmg.index import Database  # noqa: E402
from dmg.io import load_motion  # noqa: E402
from dmg.io.usd import write_usd  # noqa: E402
from dmg.motion import rotations as rot  # noqa: E402
from dmg.synthesis import ExplicitPose, Keyframe, SynthesisOptions, concatenate, synthesize  # noqa: E402


def _data() -> Path:
    return Path(os.environ.get("DMG_SHARED_DATA", REPO.parent / "shared" / "data"))


def inbetween():  # type: ignore[no-untyped-def]
    data = _data() / "bandai-namco-1" / "data"
    db = Database.build(
        [data / f"dataset-1_walk_{s}_001.bvh" for s in ("normal", "angry", "happy", "proud")],
        progress=False,
    )
    clip = load_motion(data / "dataset-1_walk_tired_001.bvh")
    lrot = rot.normalize(np.asarray(clip.local_rotations, np.float64))
    root = np.asarray(clip.root_positions, np.float64)
    step = int(round(db.fps))
    keys = [Keyframe(f / db.fps, pose=ExplicitPose(root[f], lrot[f]))
            for f in range(0, clip.num_frames, step)]
    segs = list(synthesize(db, keys, SynthesisOptions()))
    return concatenate(segs), sum(s.connected for s in segs), len(segs)


def usd_figures(motion, tmp: Path) -> None:  # type: ignore[no-untyped-def]
    from pxr import Usd, UsdGeom, UsdSkel, UsdValidation

    frames = sorted({0, 1, motion.num_frames // 3, motion.num_frames // 2, motion.num_frames - 1})
    g = motion.global_positions()[frames]
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    print(f"{'up':>3} {'units':>5} {'fmt':>5}  {'max |UsdSkel - FK| m':>21}  topology  "
          f"validator errors/warnings ({len(validators)} validators)")
    for up in ("Y", "Z"):
        for units in ("m", "cm"):
            for fmt in ("usda", "usdc"):
                path = tmp / f"inbetween_{up}_{units}.{fmt}"
                write_usd(path, motion, up=up, units=units)
                stage = Usd.Stage.Open(str(path))
                cache = UsdSkel.Cache()
                skel_root = UsdSkel.Root(stage.GetDefaultPrim())
                cache.Populate(skel_root, Usd.TraverseInstanceProxies())
                skel = next(p for p in Usd.PrimRange(skel_root.GetPrim())
                            if p.IsA(UsdSkel.Skeleton))
                query = cache.GetSkelQuery(UsdSkel.Skeleton(skel))
                ok, _ = query.GetTopology().Validate()
                got = np.array([np.array(query.ComputeJointWorldTransforms(
                    UsdGeom.XformCache(Usd.TimeCode(f))))[:, 3, :3] for f in frames])
                q = (rot.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(np.pi / 2))
                     if up == "Z" else rot.identity())
                scale = 100.0 if units == "cm" else 1.0
                want = rot.rotate(q, g) * scale
                err = float(np.abs(got - want).max()) / scale
                found = [e for e in UsdValidation.ValidationContext(validators).Validate(stage)
                         if e.GetType() in (UsdValidation.ValidationErrorType.Error,
                                            UsdValidation.ValidationErrorType.Warn)]
                print(f"{up:>3} {units:>5} {fmt:>5}  {err:>21.2e}  "
                      f"{'valid' if ok else 'INVALID':>8}  {len(found)}")


def blender_figures(motion, tmp: Path) -> None:  # type: ignore[no-untyped-def]
    path = tmp / "inbetween_blender.usdc"
    write_usd(path, motion, up="Z", units="cm")
    frames = [0, motion.num_frames // 2, motion.num_frames - 1]
    out = tmp / "blender.json"
    r = subprocess.run([sys.executable, str(REPO / "tests" / "blender_check.py"), str(path),
                        str(out), *map(str, frames)], capture_output=True, text=True)
    if r.returncode != 0:
        print(f"Blender: could not run ({(r.stderr.strip().splitlines() or ['?'])[-1]})")
        return
    rep = json.loads(out.read_text())
    order = [rep["pose_bone_order"].index(n) for n in motion.skeleton.names]
    g = motion.global_positions()
    err = max(float(np.abs(np.array(rep["heads"][str(f)])[order]
                           - g[f][:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])).max())
              for f in frames)
    print(f"Blender: {len(rep['bones'])} bones, frames {rep['frame_start']}..{rep['frame_end']}, "
          f"max |bone head - FK| {err:.2e} m; fps {rep['fps_imported']:g} after import, "
          f"{rep['fps']:g} after the README's workaround (motion: {motion.fps:g})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-blender", action="store_true")
    args = ap.parse_args()
    motion, ok, n = inbetween()
    print(f"in-between: {motion.num_frames} frames at {motion.fps:g} fps, "
          f"{ok}/{n} pairs connected")
    with tempfile.TemporaryDirectory() as tmp:
        usd_figures(motion, Path(tmp))
        if not args.no_blender:
            blender_figures(motion, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
