"""``mi-nerf train --view``: the viewer of a training, rendered from its current parameters.

:class:`TrainingView` is a training hook (mi_nerf.training.loop.Hook). It renders on the
training thread, between steps, never during one, so the viewer never touches Dr.Jit state
while a step uses it, and the training is exactly the one it would have been without it (a
deterministic run ends with the same parameters, bit for bit; tested). Its cost is bounded:
it renders only while its rendering time so far is at most ``share`` of the time since the
training started, so it takes about ``share`` of the steps at most (one frame may overshoot,
and the following steps then render nothing until the account is even). Every
``refresh_seconds`` it asks the tabs for a new frame of the changed field.

Ctrl-C finishes the step under way, writes the checkpoint of that step and stops the
training (a second Ctrl-C stops at once, as without ``--view``).
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from mi_nerf.data import splits
from mi_nerf.training import checkpoint, run_folder
from mi_nerf.viewer import serve, session

REFRESH_SECONDS = 1.0


class TrainingView:
    """Serves the viewer on ``host``:``port`` (opened at once, so a taken port fails before
    the training starts) for the run trained in ``folder``."""

    def __init__(self, folder: str | Path, host: str = serve.DEFAULT_HOST, port: int = serve.DEFAULT_PORT,
                 share: float = serve.DEFAULT_SHARE, refresh_seconds: float = REFRESH_SECONDS):
        if not 0.0 < share <= 1.0:
            raise ValueError(f"share must be in (0, 1], got {share}")
        self.folder, self.share, self.refresh_seconds = Path(folder), share, refresh_seconds
        self.server = serve.open_server(host, port)
        serve.announce(host, port)
        self.session: session.Session | None = None
        self.spent = 0.0
        """Seconds spent rendering so far."""
        self.frames = 0
        self.started = self.refreshed = 0.0
        self.stop_requested = False
        self._previous_handler = None

    def _start(self, run) -> None:
        """At the first step: the session on the run's model, and Ctrl-C deferred to the step's end."""
        source = session.Source(run.model, *serve.frame_chunks(run.config), session.dataset_cameras(run.training.dataset),
                                up_axis=(splits.read_info(run.training.dataset) or {}).get("up_axis", "z"))
        self.session = session.Session(self.server, source)
        self.started = self.refreshed = time.perf_counter()
        self._previous_handler = signal.signal(signal.SIGINT, self._interrupted)

    def _interrupted(self, number, frame) -> None:
        if self.stop_requested:
            raise KeyboardInterrupt
        self.stop_requested = True
        print("\nstopping after this step, with its checkpoint (Ctrl-C again to stop at once)", file=sys.stderr)

    def after_step(self, run) -> None:
        if self.session is None:
            self._start(run)
        if self.stop_requested:
            path = self.folder / run_folder.CHECKPOINT
            checkpoint.save(path, run.model, run.optimizer, run.step, run.trained_seconds, run.config)
            print(f"wrote {path} at step {run.step}", file=sys.stderr)
            raise KeyboardInterrupt
        now = time.perf_counter()
        if now - self.refreshed >= self.refresh_seconds:
            self.session.refresh()
            self.refreshed = now
        if self.spent > self.share * (now - self.started) or not self.session.pending():
            return
        run.sync_model()
        if self.session.render_next():
            self.frames += 1
        self.spent += time.perf_counter() - now

    def close(self) -> None:
        """Stop the server (the port is free again) and give Ctrl-C back its usual meaning."""
        if self._previous_handler is not None:
            signal.signal(signal.SIGINT, self._previous_handler)
            self._previous_handler = None
        self.server.stop()
