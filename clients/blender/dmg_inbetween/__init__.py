"""DMG In-between: Blender add-on (extension) that in-betweens an armature's keys on a
``dmg-server``.

Scripts::

    bpy.ops.dmg.inbetween(server="localhost:50051")   # runs to completion, no UI needed

From the UI (sidebar "DMG" in the 3D viewport, Dope Sheet and Graph Editor) the same
operator runs modal: the stream is read on a background thread, a timer writes each pair
into the action as it arrives, Esc cancels the call on the server. The core (no UI) is
:mod:`.core`.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from . import core

log = logging.getLogger(__name__)

HEALTH_PERIOD_S = 2.0
TIMER_PERIOD_S = 0.01  # modal timer: a pair is written within ~10 ms of its arrival
STEP_BUDGET_S = 0.03  # main-thread work per timer tick (a step ends within one bone of it)


# --------------------------------------------------------------------------------------------
# Preferences (TLS and token) and scene settings


class DMG_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    ca_file: StringProperty(  # type: ignore[valid-type]
        name="CA file", subtype="FILE_PATH", default="",
        description="PEM file of the certificate authority of a TLS server (empty: plain "
                    "connection)")
    token: StringProperty(  # type: ignore[valid-type]
        name="Token", subtype="PASSWORD", default="",
        description="Bearer token sent as 'authorization: Bearer <token>' (empty: none)")
    timeout_s: FloatProperty(  # type: ignore[valid-type]
        name="Call timeout (s)", default=300.0, min=1.0, max=3600.0)

    def draw(self, context: bpy.types.Context) -> None:
        col = self.layout.column()
        col.prop(self, "ca_file")
        col.prop(self, "token")
        col.prop(self, "timeout_s")


class DMG_LabelItem(bpy.types.PropertyGroup):
    key: StringProperty()  # type: ignore[valid-type]
    value: StringProperty()  # type: ignore[valid-type]
    use: BoolProperty(name="Use", default=False)  # type: ignore[valid-type]


class DMG_PairItem(bpy.types.PropertyGroup):
    index: IntProperty()  # type: ignore[valid-type]
    connected: BoolProperty()  # type: ignore[valid-type]
    bad: BoolProperty()  # type: ignore[valid-type]
    written: BoolProperty()  # type: ignore[valid-type]
    text: StringProperty()  # type: ignore[valid-type]


class DMG_Settings(bpy.types.PropertyGroup):
    server: StringProperty(  # type: ignore[valid-type]
        name="Server", default="localhost:50051", description="dmg-server address, host:port")
    k: IntProperty(name="k", default=16, min=1, max=256,  # type: ignore[valid-type]
                   description="Nearest neighbours per expanded node")
    b: IntProperty(name="b", default=4, min=1, max=64,  # type: ignore[valid-type]
                   description="Nodes expanded per tree and iteration")
    max_iterations: IntProperty(  # type: ignore[valid-type]
        name="Budget", default=12, min=1, max=200,
        description="Search iterations per pair (max_iterations)")
    seed: IntProperty(name="Seed", default=0, min=0)  # type: ignore[valid-type]
    selected_only: BoolProperty(  # type: ignore[valid-type]
        name="Selected keys only", default=False,
        description="Use only the selected keyframes as keys (default: every keyed frame)")
    labels: CollectionProperty(type=DMG_LabelItem)  # type: ignore[valid-type]
    pairs: CollectionProperty(type=DMG_PairItem)  # type: ignore[valid-type]
    last_message: StringProperty()  # type: ignore[valid-type]


def settings_from(context: bpy.types.Context, server: str = "") -> core.Settings:
    s = context.scene.dmg_inbetween
    prefs = _preferences(context)
    labels: dict[str, list[str]] = {}
    for item in s.labels:
        if item.use:
            labels.setdefault(item.key, []).append(item.value)
    return core.Settings(
        server=server or s.server, k=s.k, b=s.b, max_iterations=s.max_iterations, seed=s.seed,
        labels=labels, selected_only=s.selected_only,
        ca_file=prefs.ca_file if prefs else "", token=prefs.token if prefs else "",
        timeout_s=prefs.timeout_s if prefs else 300.0)


def _preferences(context: bpy.types.Context) -> Any:
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


# --------------------------------------------------------------------------------------------
# Live connection status: a background health check every HEALTH_PERIOD_S


_status: dict[str, Any] = {"server": "", "state": "UNKNOWN", "checking": False}


def _check_health(settings: core.Settings) -> None:  # background thread: no bpy
    state = core.health(settings)
    _status.update(server=settings.server, state=state, checking=False)


def _health_timer() -> float:
    try:
        context = bpy.context
        if context.scene is not None and not _status["checking"]:
            settings = settings_from(context)
            _status["checking"] = True
            threading.Thread(target=_check_health, args=(settings,), daemon=True).start()
        _redraw(context)
    except Exception:  # noqa: BLE001 - a timer must never raise
        log.debug("health timer", exc_info=True)
    return HEALTH_PERIOD_S


def _redraw(context: bpy.types.Context) -> None:
    for window in getattr(context.window_manager, "windows", []):
        for area in window.screen.areas:
            if area.type in {"VIEW_3D", "DOPESHEET_EDITOR", "GRAPH_EDITOR"}:
                area.tag_redraw()


# --------------------------------------------------------------------------------------------
# Operators


def _store_result(context: bpy.types.Context, job: core.InbetweenJob) -> None:
    s = context.scene.dmg_inbetween
    s.pairs.clear()
    for r in sorted(job.reports, key=lambda r: r.index):
        item = s.pairs.add()
        item.index, item.connected, item.bad, item.written = r.index, r.connected, r.bad, \
            r.written
        extra = " ".join(f"{k}={v}" for k, v in sorted(r.extra.items())
                         if k in ("cached", "snap_frames", "snaps", "key_error_m"))
        item.text = (f"{r.index}: {'connected' if r.connected else 'BEST EFFORT'}  "
                     f"warp {r.time_warp:.2f}  skate {r.foot_skate_cm_s:.1f} cm/s  "
                     f"{r.ms:.0f} ms{'' if r.written else '  (unchanged)'}"
                     + (f"  {extra}" if extra else ""))
    s.last_message = job.message()


class DMG_OT_inbetween(bpy.types.Operator):
    """In-between the active armature's keys on a dmg-server (Esc cancels)"""

    bl_idname = "dmg.inbetween"
    bl_label = "In-between"
    bl_options = {"REGISTER", "UNDO"}

    server: StringProperty(  # type: ignore[valid-type]
        name="Server", default="",
        description="host:port of the dmg-server (empty: the panel's address)")

    _job: core.InbetweenJob | None = None
    _timer: Any = None

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        obj = context.active_object
        return obj is not None and obj.type == "ARMATURE"

    def _prepare(self, context: bpy.types.Context) -> core.InbetweenJob | None:
        try:
            settings = settings_from(context, self.server)
            obj = context.active_object
            return core.InbetweenJob(obj, settings, core.plan(obj, settings, context.scene))
        except core.AddonError as e:
            self.report({"ERROR"}, str(e))
        except Exception as e:  # noqa: BLE001 - a report, never a traceback in the UI
            log.exception("dmg.inbetween")
            self.report({"ERROR"}, f"In-between failed: {type(e).__name__}: {e}")
        return None

    def _end(self, context: bpy.types.Context, job: core.InbetweenJob) -> set[str]:
        _store_result(context, job)
        msg = job.message()
        if job.error:
            self.report({"ERROR"}, msg)
        elif job.cancelled:
            self.report({"WARNING"}, msg)
        else:
            self.report({"INFO"}, msg)
        # Whatever was written is one undo step; nothing written: nothing to undo.
        return {"FINISHED"} if job.written_pairs else {"CANCELLED"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        job = self._prepare(context)
        if job is None:
            return {"CANCELLED"}
        try:
            job.run()
        except Exception as e:  # noqa: BLE001
            log.exception("dmg.inbetween")
            job.error = job.error or f"{type(e).__name__}: {e}"
            job.cancel()
        return self._end(context, job)

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = self._prepare(context)
        if job is None:
            return {"CANCELLED"}
        try:
            job.start()
        except Exception as e:  # noqa: BLE001
            self.report({"ERROR"}, f"In-between failed: {e}")
            return {"CANCELLED"}
        self._job = job
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_PERIOD_S, window=context.window)
        wm.modal_handler_add(self)
        context.workspace.status_text_set(f"In-between: {job.plan.pair_count} pairs on "
                                          f"{job.settings.server} (Esc cancels)")
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = self._job
        if job is None:
            return {"CANCELLED"}
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
        if event.type != "TIMER" and not job.cancelled:
            return {"PASS_THROUGH"}
        try:
            job.step(STEP_BUDGET_S)
        except Exception as e:  # noqa: BLE001
            log.exception("dmg.inbetween")
            job.error = f"{type(e).__name__}: {e}"
            job.cancel()
            job.done = True
        _store_result(context, job)
        context.workspace.status_text_set(job.message())
        _redraw(context)
        if not job.done:
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        context.workspace.status_text_set(None)
        return self._end(context, job)


class DMG_OT_refresh_labels(bpy.types.Operator):
    """Read the label values the server's database holds (DescribeDatabase)"""

    bl_idname = "dmg.refresh_labels"
    bl_label = "Refresh labels"

    def execute(self, context: bpy.types.Context) -> set[str]:
        s = context.scene.dmg_inbetween
        try:
            info = core.describe(settings_from(context))
        except core.AddonError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        used = {(i.key, i.value) for i in s.labels if i.use}
        s.labels.clear()
        for key in sorted(info.label_values):
            for value in info.label_values[key].values:
                item = s.labels.add()
                item.key, item.value, item.use = key, value, (key, value) in used
        self.report({"INFO"}, f"{info.clip_count} clips, {info.fps:g} fps, "
                              f"{len(s.labels)} label values")
        return {"FINISHED"}


# --------------------------------------------------------------------------------------------
# Panels: the same panel in three editors' sidebars


class _DmgPanel:
    layout: Any  # bpy.types.Panel's, for the type checker
    bl_region_type = "UI"
    bl_category = "DMG"
    bl_label = "In-between"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.dmg_inbetween
        layout = self.layout
        row = layout.row(align=True)
        row.prop(s, "server", text="")
        state = _status["state"] if _status["server"] == s.server else "CHECKING"
        row = layout.row()
        row.alert = state not in ("SERVING", "CHECKING")
        row.label(text=f"Server: {state}",
                  icon="CHECKMARK" if state == "SERVING" else "ERROR")
        col = layout.column(align=True)
        col.prop(s, "k")
        col.prop(s, "b")
        col.prop(s, "max_iterations")
        layout.prop(s, "selected_only")
        box = layout.box()
        row = box.row()
        row.label(text="Labels")
        row.operator("dmg.refresh_labels", text="", icon="FILE_REFRESH")
        key = None
        for item in s.labels:
            if item.key != key:
                key = item.key
                box.label(text=key)
            box.prop(item, "use", text=item.value)
        layout.operator("dmg.inbetween", icon="ANIM")
        if s.last_message:
            layout.label(text=s.last_message)
        if s.pairs:
            box = layout.box()
            for item in s.pairs:
                row = box.row()
                row.alert = item.bad
                row.label(text=item.text, icon="ERROR" if item.bad else "CHECKMARK")


class DMG_PT_view3d(_DmgPanel, bpy.types.Panel):
    bl_idname = "DMG_PT_view3d"
    bl_space_type = "VIEW_3D"


class DMG_PT_dopesheet(_DmgPanel, bpy.types.Panel):
    bl_idname = "DMG_PT_dopesheet"
    bl_space_type = "DOPESHEET_EDITOR"


class DMG_PT_graph(_DmgPanel, bpy.types.Panel):
    bl_idname = "DMG_PT_graph"
    bl_space_type = "GRAPH_EDITOR"


CLASSES = (DMG_AddonPreferences, DMG_LabelItem, DMG_PairItem, DMG_Settings, DMG_OT_inbetween,
           DMG_OT_refresh_labels, DMG_PT_view3d, DMG_PT_dopesheet, DMG_PT_graph)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.dmg_inbetween = PointerProperty(type=DMG_Settings)
    bpy.app.timers.register(_health_timer, first_interval=0.5, persistent=True)


def unregister() -> None:
    if bpy.app.timers.is_registered(_health_timer):
        bpy.app.timers.unregister(_health_timer)
    del bpy.types.Scene.dmg_inbetween
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
