"""Import a UsdSkel file into Blender (``bpy`` as a module) and dump what Blender sees.

Run in a subprocess by ``tests/test_blender.py`` so Blender's global state and its import
time stay out of the test process::

    python tests/blender_check.py IN.usda OUT.json FRAME [FRAME ...] [--export=BACK.usda]
                                  [--restore-names]

Writes JSON: the armature's bone names, the scene's frame range, fps and unit scale, and for
every requested frame (a USD time code) each bone's head in Blender world space
(``armature.matrix_world @ pose_bone.head``, Blender units). With ``--export`` Blender also
writes the imported scene back out with its own USD exporter (a third-party stage for
``dmg.io.usd.read_usd``).

Blender's USD importer sets the scene's frame range from the stage but not its frame rate
(``timeCodesPerSecond`` and ``framesPerSecond`` are ignored; Blender 5.0): ``fps_imported``
is the rate the import left, ``fps`` the rate after the README's workaround
(:func:`set_scene_fps`).

Blender names bones after the last element of each UsdSkel joint path, which ``dmg`` makes a
valid identifier (``mixamorig:Hips`` -> ``mixamorig_Hips``); the original names are the
Skeleton's ``jointNames``. With ``--restore-names`` the README's rename snippet
(:func:`restore_joint_names`) runs after the import, and ``bones`` lists the names after it.
"""

from __future__ import annotations

import json
import sys


def set_scene_fps(scene, usd_path: str) -> float:
    """The README's workaround: the scene's frame rate from the stage's timeCodesPerSecond
    (read with OpenUSD's own ``pxr``, which Blender's importer does not expose)."""
    from pxr import Usd

    rate = float(Usd.Stage.Open(usd_path).GetTimeCodesPerSecond())
    fps = max(round(rate), 1)
    scene.render.fps = fps
    scene.render.fps_base = fps / rate
    return rate


def restore_joint_names(arm, usd_path: str) -> int:
    """The README's rename: each bone named after its joint path element gets the joint's
    original name from the Skeleton's ``jointNames``. Returns the number of bones renamed."""
    from pxr import Usd, UsdSkel

    renamed = 0
    stage = Usd.Stage.Open(usd_path)  # held: its prims expire with it
    for prim in stage.Traverse():
        if not prim.IsA(UsdSkel.Skeleton):
            continue
        skel = UsdSkel.Skeleton(prim)
        paths, names = skel.GetJointsAttr().Get(), skel.GetJointNamesAttr().Get()
        if paths is None or names is None or len(paths) != len(names):
            continue
        for path, name in zip(paths, names, strict=True):
            bone = arm.data.bones.get(str(path).rsplit("/", 1)[-1])
            if bone is not None and bone.name != name:
                bone.name = str(name)
                renamed += 1
    return renamed


def main(argv: list[str]) -> int:
    import bpy

    exports = [a.split("=", 1)[1] for a in argv if a.startswith("--export=")]
    restore = "--restore-names" in argv
    src, out, *frames = [a for a in argv if not a.startswith("--")]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.wm.usd_import(filepath=src)
    scene = bpy.context.scene
    arms = [o for o in scene.objects if o.type == "ARMATURE"]
    report: dict[str, object] = {
        "import_result": sorted(result),
        "objects": sorted(f"{o.type}:{o.name}" for o in scene.objects),
        "frame_start": scene.frame_start,
        "frame_end": scene.frame_end,
        "fps_imported": scene.render.fps / scene.render.fps_base,
        "scale_length": scene.unit_settings.scale_length,
        "armatures": [a.name for a in arms],
        "bones": [],
        "heads": {},
    }
    set_scene_fps(scene, src)
    report["fps"] = scene.render.fps / scene.render.fps_base
    if arms:
        arm = arms[0]
        report["imported_bones"] = [b.name for b in arm.data.bones]
        if restore:
            report["renamed"] = restore_joint_names(arm, src)
        report["bones"] = [b.name for b in arm.data.bones]
        heads: dict[str, list[list[float]]] = {}
        for f in frames:
            scene.frame_set(int(f))
            mw = arm.matrix_world
            heads[f] = [list(mw @ pb.head) for pb in arm.pose.bones]
        report["pose_bone_order"] = [pb.name for pb in arm.pose.bones]
        report["heads"] = heads
    for path in exports:
        report["export_result"] = sorted(bpy.ops.wm.usd_export(
            filepath=path, export_animation=True, export_armatures=True,
            selected_objects_only=False,
        ))
    with open(out, "w") as fh:
        json.dump(report, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
