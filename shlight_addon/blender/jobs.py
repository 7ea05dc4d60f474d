"""Long jobs (bakes, fits, renders) with progress, Esc to cancel, undo, and headless percentage lines.

A :class:`Job` does its work in ``steps()``, a generator yielding progress fractions in [0, 1] between
chunks of work, and writes to Blender data **only** in ``commit()``. So a cancel at any point leaves
every object exactly as it was, and an operator with ``{'UNDO'}`` gets one undo step for the commit.

Operators mix in :class:`JobOperatorMixin` and implement ``make_job(context)``:

* UI (``invoke``): runs modally on a timer, in time slices, with the cursor progress bar and status
  text; Esc cancels (a right-click does not: it passes through to the rest of the interface). Any exception
  (shlight's own or not) removes the timer, ends the progress bar, clears the status text and is reported.
* Background / ``bpy.ops`` ``execute``: runs synchronously, printing a line per 10 % progress.
  A script can stop it from another thread or a handler with :func:`request_cancel`.

Job operators are ``{'UNDO'}`` without ``'REGISTER'``: no Adjust Last Operation panel, so a redo never
re-runs a multi-second job through ``execute`` without progress; their settings live in the panels.
"""
import sys
import threading
import time
import traceback

import bpy

from ..errors import CancelledError, ShlightError

#: set by :func:`request_cancel` (any thread), taken by the running job at its next step
_CANCEL_REQUEST = threading.Event()


def request_cancel():
    """Ask the running job to stop at its next step (nothing will be written)."""
    _CANCEL_REQUEST.set()


def _take_cancel_request():
    flag = _CANCEL_REQUEST.is_set()
    _CANCEL_REQUEST.clear()
    return flag


class Job:
    """Base class of long work. Subclasses set ``title`` and implement ``steps`` and ``commit``."""

    title = "Working"

    def steps(self):
        """Generator: do the work in chunks, yield a progress fraction after each chunk."""
        raise NotImplementedError

    def commit(self, context):
        """Write the finished result to Blender data; return a one-line summary for the report."""
        raise NotImplementedError

    #: ``(level, message)`` pairs reported after the commit (``{'INFO'}``, ``{'WARNING'}`` levels)
    notes = ()
    status = ""  # optional live detail ("object 2/5: Room"), shown beside the percentage


def run_job(job, on_progress=None):
    """Run a job to completion in this thread, without committing.

    ``on_progress(fraction, job)`` is called after every step; returning True cancels. A pending
    :func:`request_cancel` cancels too. Raises :class:`CancelledError` on cancel.
    """
    _take_cancel_request()
    gen = job.steps()
    try:
        for frac in gen:
            if on_progress is not None and on_progress(frac, job):
                raise CancelledError("%s cancelled" % job.title)
            if _take_cancel_request():
                raise CancelledError("%s cancelled" % job.title)
    finally:
        gen.close()


class _PercentPrinter:
    """Prints ``shlight: <title> 40% <status>`` once per 10 % step (background mode progress)."""

    def __init__(self, title):
        self.title, self.last = title, -1

    def __call__(self, frac, job):
        tenth = int(min(max(frac, 0.0), 1.0) * 10)
        if tenth > self.last:
            self.last = tenth
            print("shlight: %s %3d%% %s" % (self.title, tenth * 10, job.status), flush=True)
            sys.stdout.flush()
        return False


def ensure_object_mode(context):
    """Attributes and objects can't be written in Edit Mode: leave it before committing."""
    obj = getattr(context, "object", None)
    if obj is not None and obj.mode != "OBJECT" and bpy.ops.object.mode_set.poll():
        bpy.ops.object.mode_set(mode="OBJECT")


def failure_message(job_title, exc):
    """The report of a job that failed: shlight's own errors as they are, others with their type."""
    if isinstance(exc, ShlightError):
        return str(exc)
    return "%s failed: %s: %s (see the system console)" % (job_title, type(exc).__name__, exc)


class JobOperatorMixin:
    """Mixin for ``bpy.types.Operator`` subclasses that run a :class:`Job`."""

    bl_options = {"UNDO"}
    #: events that cancel a running job (a right-click does not: menus and the view need it)
    cancel_events = frozenset(("ESC",))
    time_slice = 0.08  # seconds of work per timer tick in the UI

    def make_job(self, context):
        raise NotImplementedError

    def _fail(self, title, exc):
        if not isinstance(exc, ShlightError):
            traceback.print_exception(type(exc), exc, exc.__traceback__)
        self.report({"ERROR"}, failure_message(title, exc))
        return {"CANCELLED"}

    def _make(self, context):
        try:
            return self.make_job(context)
        except Exception as exc:
            self._fail(getattr(self, "bl_label", "Job"), exc)
            return None

    def _finish(self, context, job):
        try:
            ensure_object_mode(context)
            summary = job.commit(context)
        except Exception as exc:
            return self._fail(job.title, exc)
        for level, message in job.notes:
            self.report({level}, message)
        if summary:
            self.report({"INFO"}, summary)
        return {"FINISHED"}

    def execute(self, context):
        job = self._make(context)
        if job is None:
            return {"CANCELLED"}
        try:
            run_job(job, _PercentPrinter(job.title))
        except CancelledError as exc:
            self.report({"WARNING"}, "%s; nothing was changed" % exc)
            return {"CANCELLED"}
        except Exception as exc:
            return self._fail(job.title, exc)
        return self._finish(context, job)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        job = self._make(context)
        if job is None:
            return {"CANCELLED"}
        self._job = job
        self._gen = job.steps()
        self._frac = 0.0
        self._timer = None
        wm = context.window_manager
        try:
            self._timer = wm.event_timer_add(0.01, window=context.window)
            wm.progress_begin(0, 1000)
            wm.modal_handler_add(self)
            self._status(context)
        except Exception as exc:
            return self._stop(context, exc)
        return {"RUNNING_MODAL"}

    def _status(self, context, text=None):
        if context.workspace is None:
            return
        if text == "":
            context.workspace.status_text_set(None)
            return
        if text is None:
            text = "shlight: %s %d%% %s  (Esc to cancel)" % (self._job.title, int(self._frac * 100),
                                                            self._job.status)
        context.workspace.status_text_set(text)

    def _cleanup(self, context):
        """Remove the timer, end the progress bar, clear the status text, close the job: each step runs
        even when an earlier one raises (the first error is raised after all of them)."""
        wm = context.window_manager
        timer, self._timer = self._timer, None
        steps = [lambda: wm.progress_end(), lambda: self._status(context, text=""), self._gen.close]
        if timer is not None:
            steps.insert(0, lambda: wm.event_timer_remove(timer))
        first = None
        for step in steps:
            try:
                step()
            except Exception as exc:
                first = first or exc
        if first is not None:
            raise first

    def _stop(self, context, exc):
        """Clean up after ``exc`` (any exception) and report it."""
        try:
            self._cleanup(context)
        except Exception as cleanup_exc:
            traceback.print_exception(type(cleanup_exc), cleanup_exc, cleanup_exc.__traceback__)
        return self._fail(self._job.title, exc)

    def modal(self, context, event):
        if event.type in self.cancel_events and event.value == "PRESS":
            try:
                self._cleanup(context)
            except Exception as exc:
                return self._fail(self._job.title, exc)
            self.report({"WARNING"}, "%s cancelled; nothing was changed" % self._job.title)
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        end = time.perf_counter() + self.time_slice
        try:
            try:
                while time.perf_counter() < end:
                    self._frac = next(self._gen)
            except StopIteration:
                self._cleanup(context)
                return self._finish(context, self._job)
            context.window_manager.progress_update(int(self._frac * 1000))
            self._status(context)
        except Exception as exc:
            return self._stop(context, exc)
        return {"RUNNING_MODAL"}


classes = ()
