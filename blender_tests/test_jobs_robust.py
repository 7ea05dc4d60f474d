"""The modal job runner (``blender.jobs.JobOperatorMixin``): Esc cancels, a right-click does not, and any
exception leaves no timer, progress cursor or status text behind and is reported; job operators have no
redo panel that would re-run them through ``execute``.

The modal path needs a window, which the ``bpy`` wheel has not: the mixin is driven here with a recording
window manager / workspace that keeps the timers, the progress bar and the status text it was given, so
"left behind" is read off what is still open at the end.
"""
import time
import types

import bpy
import pytest

from shlight_addon.blender import jobs
from shlight_addon.errors import InvalidGeometryError


class _WindowManager:
    def __init__(self):
        self.timers, self.progress, self.handlers, self.updates = set(), 0, [], []

    def event_timer_add(self, step, window=None):
        timer = object()
        self.timers.add(timer)
        return timer

    def event_timer_remove(self, timer):
        self.timers.remove(timer)   # KeyError for a timer that is not there (removed twice)

    def progress_begin(self, lo, hi):
        self.progress += 1

    def progress_end(self):
        self.progress = max(0, self.progress - 1)

    def progress_update(self, value):
        self.updates.append(value)

    def modal_handler_add(self, op):
        self.handlers.append(op)


class _Workspace:
    def __init__(self):
        self.status = None

    def status_text_set(self, text):
        self.status = text


def _context():
    return types.SimpleNamespace(window_manager=_WindowManager(), workspace=_Workspace(), window=object(),
                                 object=None, screen=None)


def _event(kind, value="NOTHING"):
    return types.SimpleNamespace(type=kind, value=value)


class _Job(jobs.Job):
    title = "Test job"

    def __init__(self, fail_at=None, error=ZeroDivisionError, fail_commit=False):
        self.fail_at, self.error, self.fail_commit = fail_at, error, fail_commit
        self.committed = False
        self.closed = False

    def steps(self):
        try:
            for i in range(6):
                if i == self.fail_at:
                    raise self.error("boom at step %d" % i)
                time.sleep(0.002)
                yield i / 5.0
        finally:
            self.closed = True

    def commit(self, context):
        if self.fail_commit:
            raise KeyError("commit broke")
        self.committed = True
        return "done"


class _Operator(jobs.JobOperatorMixin):
    time_slice = 0.001   # with 2 ms steps: one step per timer event

    def __init__(self, job):
        self.job, self.reports = job, []

    def make_job(self, context):
        return self.job

    def report(self, level, message):
        self.reports.append((set(level), message))


def _start(job, monkeypatch):
    """``invoke`` as in the interface (``bpy.app.background`` False, a window): the modal path starts."""
    monkeypatch.setattr(jobs, "bpy", types.SimpleNamespace(app=types.SimpleNamespace(background=False)))
    ctx = _context()
    op = _Operator(job)
    assert op.invoke(ctx, _event("LEFTMOUSE", "PRESS")) == {"RUNNING_MODAL"}
    assert ctx.window_manager.handlers == [op] and ctx.window_manager.progress == 1
    return op, ctx


def _nothing_left(ctx):
    assert ctx.window_manager.timers == set()
    assert ctx.window_manager.progress == 0
    assert ctx.workspace.status is None


def _run(op, ctx, limit=50):
    for _ in range(limit):
        result = op.modal(ctx, _event("TIMER"))
        if result != {"RUNNING_MODAL"}:
            return result
    raise AssertionError("the job did not end")


@pytest.mark.parametrize("error", [ZeroDivisionError, RuntimeError, MemoryError, InvalidGeometryError])
def test_an_exception_in_a_step_leaves_nothing_behind(error, monkeypatch):
    job = _Job(fail_at=2, error=error)
    op, ctx = _start(job, monkeypatch)
    assert ctx.window_manager.timers and ctx.workspace.status.startswith("shlight: Test job")
    assert _run(op, ctx) == {"CANCELLED"}
    _nothing_left(ctx)
    assert job.closed and not job.committed
    levels, message = op.reports[-1]
    assert levels == {"ERROR"} and "boom at step 2" in message
    if error is not InvalidGeometryError:      # a foreign error is named by its type
        assert error.__name__ in message and "Test job failed" in message


def test_an_exception_in_commit_leaves_nothing_behind(monkeypatch):
    job = _Job(fail_commit=True)
    op, ctx = _start(job, monkeypatch)
    assert _run(op, ctx) == {"CANCELLED"}
    _nothing_left(ctx)
    assert op.reports[-1][0] == {"ERROR"} and "commit broke" in op.reports[-1][1]


def test_an_exception_in_the_status_update_leaves_nothing_behind(monkeypatch):
    job = _Job()
    op, ctx = _start(job, monkeypatch)
    calls = {"n": 0}
    real = ctx.window_manager.progress_update

    def broken(value):
        calls["n"] += 1
        real(value)
        raise ValueError("progress bar broke")

    ctx.window_manager.progress_update = broken
    assert op.modal(ctx, _event("TIMER")) == {"CANCELLED"}
    _nothing_left(ctx)
    assert calls["n"] == 1 and job.closed and "progress bar broke" in op.reports[-1][1]


def test_right_click_passes_through_and_esc_cancels(monkeypatch):
    job = _Job()
    op, ctx = _start(job, monkeypatch)
    assert op.modal(ctx, _event("TIMER")) == {"RUNNING_MODAL"}
    assert op.modal(ctx, _event("RIGHTMOUSE", "PRESS")) == {"PASS_THROUGH"}
    assert ctx.window_manager.timers and not job.closed          # still running
    assert op.modal(ctx, _event("TIMER")) == {"RUNNING_MODAL"}
    assert op.modal(ctx, _event("ESC", "PRESS")) == {"CANCELLED"}
    _nothing_left(ctx)
    assert job.closed and not job.committed
    assert op.reports[-1][0] == {"WARNING"} and "nothing was changed" in op.reports[-1][1]


def test_a_finished_job_commits_and_cleans_up(monkeypatch):
    job = _Job()
    op, ctx = _start(job, monkeypatch)
    assert _run(op, ctx) == {"FINISHED"}
    _nothing_left(ctx)
    assert job.committed and op.reports[-1] == ({"INFO"}, "done")


def test_execute_reports_a_foreign_exception():
    """The synchronous path (scripts, background mode) reports any exception as an error too."""
    job = _Job(fail_at=1, error=KeyError)
    op = _Operator(job)
    assert op.execute(types.SimpleNamespace(object=None)) == {"CANCELLED"}
    assert job.closed and op.reports[-1][0] == {"ERROR"} and "KeyError" in op.reports[-1][1]


def test_long_jobs_have_no_redo_panel():
    """REGISTER would show Adjust Last Operation, which re-runs the whole job through execute(), with no
    progress; the job operators keep UNDO only (one undo step for the commit)."""
    from shlight_addon.blender import ops_bake, ops_render, ops_spheres, ops_volume
    for cls in (ops_bake.SHLIGHT_OT_bake_visibility, ops_volume.SHLIGHT_OT_bake_volume,
                ops_spheres.SHLIGHT_OT_fit_spheres):
        assert issubclass(cls, jobs.JobOperatorMixin)
        assert cls.bl_options == {"UNDO"}, cls
    assert "REGISTER" not in ops_render.SHLIGHT_OT_render_preview.bl_options


def test_a_failing_start_leaves_nothing_behind(monkeypatch):
    """``invoke`` itself: when adding the modal handler fails, the timer and the progress bar it already
    started are removed again."""
    monkeypatch.setattr(jobs, "bpy", types.SimpleNamespace(app=types.SimpleNamespace(background=False)))
    ctx = _context()

    def refuse(op):
        raise RuntimeError("no modal handler")

    ctx.window_manager.modal_handler_add = refuse
    job = _Job()
    op = _Operator(job)
    assert op.invoke(ctx, _event("LEFTMOUSE", "PRESS")) == {"CANCELLED"}
    _nothing_left(ctx)
    assert not job.committed and "no modal handler" in op.reports[-1][1]
