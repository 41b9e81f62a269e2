"""Drive the DMG In-between add-on in Blender (``bpy`` as a module) for
``tests/test_blender_addon.py`` and ``bench/blender.py``; run in a subprocess::

    python tests/blender_addon_check.py CONFIG.json OUT.json

CONFIG: ``addon_parent`` (folder holding the staged ``dmg_inbetween`` package), ``bvh``,
``every`` (keep every Nth frame as a key), ``keys`` (how many keys), ``server``, ``steps``
(any of ``inbetween``, ``move_key``, ``cancel``, ``modal``, ``render``), ``out_dir``.

Writes OUT.json (what happened) and, per in-between run, ``<out_dir>/<run>.npz``: the wire
pose Blender's action gives at every frame from the first key to the last (``frames``,
``lrot`` (F, J, 4), ``pos`` (F, 3)) and the request the add-on sent (``<run>.request.bin``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import bpy
import numpy as np


def import_keys(bvh: str, every: int, keys: int) -> bpy.types.Object:
    """Import a BVH (cm -> m) with Blender's own importer and keep every ``every``-th frame,
    the first ``keys`` of them, as the animator's keys."""
    bpy.ops.import_anim.bvh(filepath=bvh, global_scale=0.01, update_scene_fps=True,
                            update_scene_duration=True)
    obj = bpy.context.view_layer.objects.active
    assert obj is not None and obj.type == "ARMATURE"
    from dmg_inbetween import core

    for fc in core._channelbag(obj).fcurves:
        kps = fc.keyframe_points
        n = len(kps)
        co = np.empty(2 * n, np.float32)
        kps.foreach_get("co", co)
        first = co[0]
        keep = ((co[0::2] - first) % every == 0) & ((co[0::2] - first) < every * keys)
        kept = co.reshape(-1, 2)[keep].ravel()
        kps.clear()
        kps.add(len(kept) // 2)
        kps.foreach_set("co", kept)
        if len(kps) > 1:  # one key of each kind the animator may use
            kps[1].type = "BREAKDOWN"
            kps[-1].handle_left_type = kps[-1].handle_right_type = "FREE"
            kps[-1].handle_left[1] += 0.01
        fc.update()
    return obj


def snapshot(obj: bpy.types.Object) -> dict[str, list]:
    """Every non-generated key of every F-curve, as plain values (auto handles excepted)."""
    from dmg_inbetween import core

    out: dict[str, list] = {}
    for fc in core._channelbag(obj).fcurves:
        rows = []
        for kp in fc.keyframe_points:
            if kp.type == "GENERATED":
                continue
            # Auto handles follow their neighbours (Blender recomputes them); set ones must
            # stay as the animator left them.
            free = {"FREE", "ALIGNED"}
            rows.append([list(kp.co), kp.type, kp.interpolation, kp.handle_left_type,
                         kp.handle_right_type,
                         list(kp.handle_left) if kp.handle_left_type in free else None,
                         list(kp.handle_right) if kp.handle_right_type in free else None])
        if rows:  # curves the add-on created hold only GENERATED keys
            out[f"{fc.data_path}[{fc.array_index}]"] = rows
    return out


def dump(obj: bpy.types.Object, rig: Any, keys: list[float], path: Path) -> dict[str, Any]:
    """The action's wire pose at every frame from the first key to the last."""
    from dmg_inbetween import core

    frames = np.arange(keys[0], keys[-1] + 1)
    basis = core.basis_rotations(obj, rig, frames.tolist())
    lrot, pos = core.wire_pose(rig, basis, core.root_locations(obj, rig, frames.tolist()))
    np.savez(path, frames=frames, lrot=lrot, pos=pos)
    generated = 0
    for fc in core._channelbag(obj).fcurves:
        types = np.empty(len(fc.keyframe_points), np.int32)
        fc.keyframe_points.foreach_get("type", types)
        generated += int((types == core.GENERATED).sum())
    return {"frames": len(frames), "generated_keys": generated}


def modal(cfg: dict[str, Any], scene: bpy.types.Scene, out_dir: Path) -> dict[str, Any]:
    """The modal operator's loop without a window: a timer tick every TIMER_PERIOD_S runs
    one ``step(STEP_BUDGET_S)``, as ``DMG_OT_inbetween.modal`` does. Measures the time to
    fill the timeline and the longest main-thread step (how long the UI would block)."""
    import dmg_inbetween
    from dmg_inbetween import core

    obj = import_keys(cfg["bvh"], cfg["every"], cfg["keys"])
    settings = core.Settings(server=cfg["server"])
    p = core.plan(obj, settings, scene)
    n = len(list(out_dir.glob("modal*.npz")))
    run = f"modal{n}"
    (out_dir / f"{run}.request.bin").write_bytes(p.request.SerializeToString())
    job = core.InbetweenJob(obj, settings, p)
    steps: list[float] = []
    arrivals: list[float] = []
    job.start()
    next_tick = time.perf_counter()
    while not job.done:
        next_tick += dmg_inbetween.TIMER_PERIOD_S
        time.sleep(max(0.0, next_tick - time.perf_counter()))
        t0 = time.perf_counter()
        before = len(job.reports)
        job.step(dmg_inbetween.STEP_BUDGET_S)
        steps.append(time.perf_counter() - t0)
        arrivals += [time.perf_counter() - job.t_start] * (len(job.reports) - before)
    info = {"fill_s": job.t_done - job.t_start, "longest_step_s": max(steps),
            "busy_s": sum(steps),
            "ticks": len(steps), "pairs": p.pair_count, "written": job.written_pairs,
            "pair_done_s": arrivals, "error": job.error,
            "server_compute_s": job.summary.compute_time_s if job.summary else None}
    info.update(dump(obj, p.rig, p.frames, out_dir / f"{run}.npz"))
    return info


def render(obj: bpy.types.Object, rig: Any, keys: list[float], path: str) -> None:
    """A picture of the in-betweened armature: its bones as tubes every few frames from the
    first key to the last (keys gold, in-betweens grey-blue), side view, Workbench engine."""
    scene = bpy.context.scene
    mats = {}
    for name, rgba in (("key", (0.95, 0.65, 0.05, 1)), ("gen", (0.35, 0.45, 0.6, 1))):
        m = bpy.data.materials.new(name)
        m.diffuse_color = rgba
        mats[name] = m
    frames = sorted(set(np.arange(keys[0], keys[-1] + 1, 10).tolist()) | set(keys))
    helpers = set(rig.names[:rig.root])  # static joints above the motion root
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for f in frames:
        scene.frame_set(int(f))
        curve = bpy.data.curves.new(f"pose{int(f)}", "CURVE")
        curve.dimensions = "3D"
        is_key = f in keys
        curve.bevel_depth = 0.022 if is_key else 0.012
        mw = obj.matrix_world
        # Sticks from each joint to its parent's joint (bone heads: the joints the wire
        # carries; BVH-imported bone tails point anywhere at a branching joint).
        for pb in obj.pose.bones:
            if pb.parent is None or pb.parent.name in helpers or pb.name in helpers:
                continue
            head, tail = mw @ pb.parent.head, mw @ pb.head
            if (tail - head).length < 1e-4:
                continue
            spline = curve.splines.new("POLY")
            spline.points.add(1)
            spline.points[0].co = (*head, 1)
            spline.points[1].co = (*tail, 1)
            lo = np.minimum(lo, np.minimum(head, tail))
            hi = np.maximum(hi, np.maximum(head, tail))
        ob = bpy.data.objects.new(curve.name, curve)
        ob.data.materials.append(mats["key" if is_key else "gen"])
        scene.collection.objects.link(ob)
    obj.hide_render = True
    bpy.ops.mesh.primitive_plane_add(size=60, location=(0, 0, 0))
    ground = bpy.context.active_object
    gm = bpy.data.materials.new("ground")
    gm.diffuse_color = (0.9, 0.9, 0.88, 1)
    ground.data.materials.append(gm)
    centre = (lo + hi) / 2
    extent = hi - lo
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    cam.data.type = "ORTHO"
    width, height = 1600, 560
    # A level side view across the axis the walk spreads most along, everything in frame.
    along_x = extent[0] >= extent[1]
    span = float(max(extent[0], extent[1]))
    cam.data.ortho_scale = max(span + 0.6, (extent[2] + 0.4) * width / height)
    z = float(centre[2])
    if along_x:
        cam.location = (float(centre[0]), float(centre[1]) - 20, z)
        cam.rotation_euler = (np.pi / 2, 0, 0)
    else:
        cam.location = (float(centre[0]) + 20, float(centre[1]), z)
        cam.rotation_euler = (np.pi / 2, 0, np.pi / 2)
    scene.camera = cam
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.color_type = "MATERIAL"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.show_shadows = True
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)


def metarig(cfg: dict[str, Any], scene: bpy.types.Scene, out_dir: Path) -> dict[str, Any]:
    """Any rig: Rigify's human metarig (159 bones: face, fingers; its own rest pose and bone
    rolls), four keys the way an animator sets them (legs swung, the torso moved forward),
    24 fps, in-betweened by the operator."""
    import addon_utils
    import dmg_inbetween
    from dmg_inbetween import core
    from mathutils import Euler

    addon_utils.enable("rigify")
    bpy.ops.object.armature_human_metarig_add()
    obj = bpy.context.view_layer.objects.active
    scene.render.fps, scene.render.fps_base = 24, 1.0
    for f, swing in ((1, 0.0), (25, 0.5), (49, -0.5), (73, 0.0)):
        for side, sign in (("L", 1), ("R", -1)):
            pb = obj.pose.bones[f"thigh.{side}"]
            pb.rotation_mode = "QUATERNION"
            pb.rotation_quaternion = Euler((sign * swing, 0, 0)).to_quaternion()
            pb.keyframe_insert("rotation_quaternion", frame=f)
        hips = obj.pose.bones["spine"]
        hips.location = (0, 0.6 * (f - 1) / 24, 0)  # bone Y: up the spine, but moves it
        hips.keyframe_insert("location", frame=f)
    before = snapshot(obj)
    rig = core.rig_from_armature(obj)
    # The operator's own settings (the panel's), so the saved request is the one it sends.
    p = core.plan(obj, dmg_inbetween.settings_from(bpy.context, cfg["server"]), scene)
    (out_dir / "metarig.request.bin").write_bytes(p.request.SerializeToString())
    result = bpy.ops.dmg.inbetween(server=cfg["server"])
    info = {"result": sorted(result), "keys": p.frames, "joints": len(rig.names),
            "root": rig.names[rig.root], "keys_unchanged": snapshot(obj) == before,
            "channels": 3 + sum(core._rotation_channels(m)[1] for m in rig.rotation_modes),
            "keyed_curves": len(before),
            "modes": sorted(set(rig.rotation_modes)),
            "message": scene.dmg_inbetween.last_message}
    info.update(dump(obj, rig, p.frames, out_dir / "metarig.npz"))
    return info


def panel_data(cfg: dict[str, Any], scene: bpy.types.Scene) -> dict[str, Any]:
    """What the panel shows and sends: live health, the label values from DescribeDatabase
    (refresh operator), a chosen filter in the request, the last result's pair rows."""
    import dmg_inbetween
    from dmg_inbetween import core

    s = scene.dmg_inbetween
    s.server = cfg["server"]
    out: dict[str, Any] = {
        "health": core.health(core.Settings(server=cfg["server"])),
        "health_down": core.health(core.Settings(server="127.0.0.1:9")),
        "refresh": sorted(bpy.ops.dmg.refresh_labels()),
    }
    out["labels"] = sorted({(i.key, i.value) for i in s.labels})
    for item in s.labels:
        item.use = (item.key, item.value) == ("content", "walk")
    settings = dmg_inbetween.settings_from(bpy.context)
    out["settings_labels"] = settings.labels
    obj = bpy.context.view_layer.objects.active
    p = core.plan(obj, settings, scene)
    out["request_labels"] = {k: list(v.values) for k, v in p.request.options.labels.items()}
    out["request_fps"] = p.request.options.fps
    out["pair_rows"] = [[i.text, i.bad] for i in s.pairs]
    return out


def tls(cfg: dict[str, Any]) -> dict[str, Any]:
    """The preferences' CA file and token against a TLS server that wants a bearer token."""
    from dmg_inbetween import core

    target, ca, token = cfg["tls_server"], cfg["ca_file"], cfg["token"]

    def describe(settings: core.Settings) -> str:
        try:
            return f"clips={core.describe(settings).clip_count}"
        except core.AddonError as e:
            return str(e)

    return {
        "health": core.health(core.Settings(server=target, ca_file=ca, token=token)),
        "describe": describe(core.Settings(server=target, ca_file=ca, token=token)),
        "describe_no_token": describe(core.Settings(server=target, ca_file=ca)),
        "describe_plaintext": describe(core.Settings(server=target, token=token)),
        "missing_ca": describe(core.Settings(server=target, ca_file="/nonexistent.pem")),
    }


def replay(cfg: dict[str, Any], scene: bpy.types.Scene, out_dir: Path) -> dict[str, Any]:
    """The add-on's own main-thread cost without waiting for the server: the whole stream is
    received first, queued at once, then written by the modal loop's steps."""
    import dmg_inbetween
    from dmg_inbetween import core
    from dmg_inbetween._vendor import dmg_pb2_grpc as pb_grpc

    obj = import_keys(cfg["bvh"], cfg["every"], cfg["keys"])
    settings = core.Settings(server=cfg["server"])
    p = core.plan(obj, settings, scene)
    with core.channel(settings) as ch:
        msgs = list(pb_grpc.DmgServiceStub(ch).Synthesize(p.request, timeout=120))
    job = core.InbetweenJob(obj, settings, p)
    for msg in msgs:
        job.events.put(("msg", msg))
    job.events.put(("end", None))
    steps = []
    t0 = time.perf_counter()
    while not job.done:
        s0 = time.perf_counter()
        job.step(dmg_inbetween.STEP_BUDGET_S)
        steps.append(time.perf_counter() - s0)
    return {"total_s": time.perf_counter() - t0, "longest_step_s": max(steps),
            "steps": len(steps), "pairs": len(job.written_pairs), "error": job.error}


def euler_check() -> dict[str, float]:
    """The add-on's vectorized Euler conversion against ``mathutils`` (``to_euler(order,
    compat)`` frame by frame) on random rotation sequences, and Euler -> quaternion back:
    the largest difference per order, radians and quaternion components."""
    from dmg_inbetween import core
    from mathutils import Euler, Quaternion

    rng = np.random.default_rng(0)
    out: dict[str, float] = {}
    for order in core._EULER_ORDERS:
        # Random rotations, and a slow walk near gimbal lock (middle angle about 90 degrees).
        q = rng.normal(size=(120, 6, 4))
        walk = np.stack([np.linspace(0, 9, 120), np.full(120, np.pi / 2 - 1e-3),
                         np.linspace(0, -7, 120)], -1)
        q[:, 0] = [Euler(w, order).to_quaternion() for w in walk]
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        start = np.array([Quaternion(x).to_euler(order) for x in q[0]])
        got = core.euler_values(q, order, start)
        ref = np.empty_like(got)
        for j in range(q.shape[1]):
            prev = Quaternion(q[0, j]).to_euler(order)
            for n in range(len(q)):
                prev = Quaternion(q[n, j]).to_euler(order, prev)
                ref[n, j] = prev
        back = core.euler_to_quaternions(got, order)
        out[order] = float(np.abs(got - ref)[:, 1:].max())
        # 1e-3 rad from gimbal lock the outer angles amplify mathutils' float32 by ~1000.
        out[f"{order}_gimbal"] = float(np.abs(got - ref)[:, 0].max())
        out[f"{order}_back"] = float(np.minimum(np.abs(back - q), np.abs(back + q)).max())
    return out


def _op_error(**kw: Any) -> str:
    """The operator's error report (bpy.ops raises it as RuntimeError for scripts)."""
    try:
        bpy.ops.dmg.inbetween(**kw)
    except RuntimeError as e:
        return str(e)
    return ""


def errors(cfg: dict[str, Any]) -> dict[str, str]:
    """What the user is told when the server is down, the keys are bad, joints unmapped."""
    out = {"server_down": _op_error(server="127.0.0.1:9")}
    import_keys(cfg["bvh"], 10_000, 1)  # one key only
    out["one_key"] = _op_error(server=cfg["server"])
    stick = _armature("stick", [("a", None, (0, 0, 0), (0, 0, 1)),
                                ("b", "a", (0, 0, 1), (0, 0, 2)),
                                ("c", "b", (0, 0, 2), (0, 0, 3))])
    for f in (1, 31):
        stick.pose.bones["a"].keyframe_insert("location", frame=f)
        stick.pose.bones["b"].keyframe_insert("rotation_quaternion", frame=f)
    out["unmapped_joint"] = _op_error(server=cfg["server"])
    return out


def _armature(name: str, bones: list[tuple[str, str | None, tuple, tuple]]
              ) -> bpy.types.Object:
    """A new armature, ``(name, parent, head, tail)`` per bone, made the active object."""
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    for bname, parent, head, tail in bones:
        eb = arm.edit_bones.new(bname)
        eb.head, eb.tail = head, tail
        if parent:
            eb.parent = arm.edit_bones[parent]
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


RIGIFY_NAMES = {
    "joint_Root": "root", "Hips": "spine", "Spine": "spine.001", "Chest": "spine.002",
    "Neck": "spine.004", "Head": "spine.006",
    **{f"{a}_{s}": f"{b}.{s}" for s in "LR" for a, b in (
        ("Shoulder", "shoulder"), ("UpperArm", "upper_arm"), ("LowerArm", "forearm"),
        ("Hand", "hand"), ("UpperLeg", "thigh"), ("LowerLeg", "shin"), ("Foot", "foot"),
        ("Toes", "toe"))},
}


def renamed_rig(cfg: dict[str, Any], scene: bpy.types.Scene, out_dir: Path) -> dict[str, Any]:
    """Any rig: the BVH armature with Blender metarig (Rigify) bone names, the scene at 24 fps
    (the keys every 60 frames are then 2.5 s apart), in-betweened by the operator."""
    import dmg_inbetween
    from dmg_inbetween import core

    obj = import_keys(cfg["bvh"], cfg["every"], cfg["keys"])
    for bone in obj.data.bones:
        bone.name = RIGIFY_NAMES[bone.name]  # Blender renames the F-curve paths too
    scene.render.fps, scene.render.fps_base = 24, 1.0
    before = snapshot(obj)
    rig = core.rig_from_armature(obj)
    # The operator's own settings (the panel's), so the saved request is the one it sends.
    p = core.plan(obj, dmg_inbetween.settings_from(bpy.context, cfg["server"]), scene)
    (out_dir / "rig.request.bin").write_bytes(p.request.SerializeToString())
    result = bpy.ops.dmg.inbetween(server=cfg["server"])
    info = {"result": sorted(result), "keys": p.frames, "joints": rig.names,
            "keys_unchanged": snapshot(obj) == before, "scene_fps": core.scene_fps(scene),
            "message": scene.dmg_inbetween.last_message}
    info.update(dump(obj, rig, p.frames, out_dir / "rig.npz"))
    return info


def main(argv: list[str]) -> int:
    cfg = json.loads(Path(argv[0]).read_text())
    out_dir = Path(cfg["out_dir"])
    sys.path.insert(0, cfg["addon_parent"])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import dmg_inbetween
    from dmg_inbetween import core

    dmg_inbetween.register()
    report: dict[str, Any] = {"steps": {}}
    obj = import_keys(cfg["bvh"], cfg["every"], cfg["keys"])
    scene = bpy.context.scene
    report["scene_fps"] = core.scene_fps(scene)
    before = snapshot(obj)
    settings = dmg_inbetween.settings_from(bpy.context, cfg["server"])
    rig = core.rig_from_armature(obj)
    report["rig"] = {"joints": rig.names, "root": rig.root}

    def inbetween(run: str) -> dict[str, Any]:
        p = core.plan(obj, settings, scene)
        (out_dir / f"{run}.request.bin").write_bytes(p.request.SerializeToString())
        t0 = time.perf_counter()
        result = bpy.ops.dmg.inbetween(server=cfg["server"])
        s = scene.dmg_inbetween
        info = {"result": sorted(result), "s": time.perf_counter() - t0, "keys": p.frames,
                "written": [i.index for i in s.pairs if i.written],
                "pairs": [i.text for i in s.pairs], "message": s.last_message}
        info.update(dump(obj, rig, p.frames, out_dir / f"{run}.npz"))
        return info

    for step in cfg["steps"]:
        if step == "inbetween":
            report["steps"]["run1"] = inbetween("run1")
            report["keys_unchanged"] = snapshot(obj) == before
        elif step == "move_key":
            # Move the root of key 2 by 10 cm along the bone's X: a key's pose changes.
            keys = core.key_frames(obj, rig)
            curves = core.fcurve_map(obj)
            fc = curves[(core.bone_path(rig.names[rig.root], "location"), 0)]
            for kp in fc.keyframe_points:
                if kp.co[0] == keys[2] and kp.type != "GENERATED":
                    kp.co[1] += 0.1
                    kp.handle_left[1] += 0.1
                    kp.handle_right[1] += 0.1
            fc.update()
            moved = snapshot(obj)
            report["steps"]["run2"] = inbetween("run2")
            report["keys_unchanged_after_move"] = snapshot(obj) == moved
        elif step == "cancel":
            settings_long = core.Settings(server=cfg["server"], max_iterations=12)
            other = import_keys(cfg["bvh"], cfg.get("cancel_every", 5), 10_000)
            p = core.plan(other, settings_long, scene)
            job = core.InbetweenJob(other, settings_long, p)
            job.start()
            while not job.reports and not job.done:
                job.step(0.05, wait_s=0.05)
            t_cancel = time.perf_counter()
            job.cancel()
            while not job.done:
                job.step(0.05, wait_s=0.05)
            report["steps"]["cancel"] = {
                "pairs": p.pair_count, "received": len(job.reports), "error": job.error,
                "cancelled": job.cancelled, "end_after_cancel_s": time.perf_counter() - t_cancel,
                "message": job.message()}
        elif step == "modal":
            report["steps"].setdefault("modal", []).append(modal(cfg, scene, out_dir))
        elif step == "render":
            render(obj, rig, core.key_frames(obj, rig), cfg["picture"])
        elif step == "rig":
            report["steps"]["rig"] = renamed_rig(cfg, scene, out_dir)
        elif step == "metarig":
            report["steps"]["metarig"] = metarig(cfg, scene, out_dir)
        elif step == "panel":
            report["steps"]["panel"] = panel_data(cfg, scene)
        elif step == "tls":
            report["steps"]["tls"] = tls(cfg)
        elif step == "replay":
            report["steps"].setdefault("replay", []).append(replay(cfg, scene, out_dir))
        elif step == "euler":
            report["steps"]["euler"] = euler_check()
        elif step == "errors":
            report["steps"]["errors"] = errors(cfg)
    report["before"] = before
    report["after"] = snapshot(obj)
    Path(argv[1]).write_text(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
