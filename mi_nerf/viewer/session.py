"""The viewer's scene and its progressive frames, on a viser server.

Every browser tab (a viser client) has its own camera and panel. The scene all tabs share:
the run's scene box (wireframe) and the dataset's cameras as frustums with their images
(clicking one moves the tab's camera there); a tab hides the frustums near its camera, whose
images would cover its view. Each tab's panel: the output, the depth
estimator, a list of the dataset's cameras, the run's mesh (when there is one), a line of
metrics at a dataset camera, and the frame-time readout. The frames carry their depth, so
the box and the frustums hide behind the rendered surface; while the mesh is shown they do
not, and the mesh is drawn over the render.

Rendering (:meth:`Session.render_next`) happens on one thread, the caller's: ``mi-nerf view``'s
main thread, or the training thread between steps (mi_nerf.viewer.training_view), so nothing
touches Dr.Jit concurrently. The viser callbacks only record what changed. Frames are
progressive: a camera that moves gets frames of LEVELS[0] pixels along its longer side;
one that has rested REST_SECONDS is refined level by level up to the canvas's size
(:meth:`Session._sides`). A
change (camera, output, estimator) makes the frame being rendered stale: it is abandoned
before its next chunk of rays (:class:`Superseded`), so no stale frame is ever finished or
queued.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mi_nerf.data import files, splits
from mi_nerf.data.cameras import Intrinsics
from mi_nerf.errors import UserError
from mi_nerf.geometry.mesh import Mesh
from mi_nerf.rendering import images
from mi_nerf.viewer import outputs, viewpoints

LEVELS = (64, 128, 256, 512, 1024, 2048)  # pixels along the frame's longer side, coarse to fine
LAST_STEP = 0.6  # the last level below the canvas is at most this share of its longer side
REST_SECONDS = 0.15  # a camera unchanged this long is at rest: refine its frame
FRUSTUM_SCALE = 0.06  # a frustum's depth, as a share of the scene box's diagonal
HIDE_WITHIN = 0.25  # a tab hides the frustums of the cameras closer to its own than this share of the diagonal
THUMBNAIL_SIDE = 64  # pixels along a frustum image's longer side
SPLIT_COLOURS = {"train": (40, 110, 230), "val": (120, 120, 120), "test": (230, 120, 20)}
FREE = "(free)"  # the camera list's entry for a camera at no dataset camera
SAME_POSE = 1e-3  # a tab's camera is at a dataset camera: position within this x the box's diagonal,
                  # rotation entries within this


class Superseded(Exception):
    """The frame being rendered is stale: its tab's camera or settings changed."""


@dataclass(frozen=True)
class DatasetCamera:
    """One dataset view: its ``split`` and ``index``, ``camera_to_world`` (4, 4) Blender,
    full-resolution ``intrinsics``, and its image and ground-truth depth files."""

    split: str
    index: int
    camera_to_world: np.ndarray
    intrinsics: Intrinsics
    image: Path

    @property
    def name(self) -> str:
        """'test r_3' (the file's stem)."""
        return f"{self.split} {self.image.stem}"

    def ground_truth(self) -> outputs.GroundTruth | None:
        """The view's exact depth EXR as depth-eval reads it, or None without one."""
        path = splits.depth_path(self.image)
        if not path.exists():
            return None
        channels = files.read_exr(path, required=("Z", "A"))
        return outputs.GroundTruth(self.name, channels["Z"], channels["A"])


def dataset_cameras(dataset: str | Path) -> list[DatasetCamera]:
    """The cameras of every split the dataset has (train, val, test; a missing split is skipped)."""
    cameras = []
    for split in splits.SPLITS:
        try:
            matrices, intrinsics = splits.load_cameras(dataset, split)
            paths = splits.frame_images(dataset, split)
        except UserError:
            continue
        cameras += [DatasetCamera(split, index, matrix, intrinsics, path)
                    for index, (matrix, path) in enumerate(zip(matrices, paths))]
    return cameras


def thumbnail(path: Path) -> np.ndarray:
    """The image at ``path`` on white, subsampled to about THUMBNAIL_SIDE pixels, (h, w, 3) uint8."""
    image = files.read_png(path)
    step = max(1, math.ceil(max(image.shape[:2]) / THUMBNAIL_SIDE))
    image = image[::step, ::step]
    return outputs.to_bytes(image[..., :3] * image[..., 3:] + (1.0 - image[..., 3:]))


@dataclass
class Source:
    """What a session shows: a model with ``render`` (mi_nerf.rendering.images.RayRenderer),
    ``near``/``far``/``box_min``/``box_max``; ``chunk``: the rays per chunk ``mi-nerf render``
    uses, for the depth-error frames (a pixel's value changes in its last bits with the chunk
    size, and those frames must score exactly as depth-eval scores ``render``'s EXRs);
    ``frame_chunk``: the rays per chunk of the other frames; the dataset's cameras; the run's
    mesh, or None."""

    model: object
    chunk: int
    frame_chunk: int
    cameras: list[DatasetCamera]
    mesh: Mesh | None = None
    up_axis: str = "z"

    @property
    def depth_estimators(self) -> tuple[str, ...]:
        """The estimators the model offers, its default first (surface for an sdf run,
        mi_nerf.rendering.images.default_estimator)."""
        return images.estimators(self.model)


@dataclass
class Frame:
    """A finished frame: what it showed, at which level, how long it took."""

    output: str
    width: int
    height: int
    seconds: float
    level: int
    model_version: int


@dataclass
class Tab:
    """One browser tab: its camera as last reported, its settings, and its last frame.
    ``generation`` counts the changes; a frame started under an older one is stale."""

    client: object
    panel: dict = field(default_factory=dict)
    viewpoint: viewpoints.Viewpoint | None = None
    generation: int = 0
    changed_at: float = 0.0
    jumped_to: DatasetCamera | None = None
    done_generation: int = -1
    done_level: int = -1
    last: Frame | None = None
    metrics_line: str = ""
    frustums: dict = field(default_factory=dict)
    hidden: set[str] = field(default_factory=set)
    """The names of the dataset cameras whose frustums the tab hides (those near its camera)."""


class Session:
    """The viewer on a viser ``server`` for ``source``; :meth:`render_next` does the work."""

    def __init__(self, server, source: Source):
        self.server, self.source = server, source
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.tabs: dict[int, Tab] = {}
        self.model_version = 0
        self._truths: dict[str, outputs.GroundTruth | None] = {}
        self._thumbnails: dict[str, np.ndarray] = {}
        model = source.model
        self.box = np.stack([np.asarray(model.box_min, np.float64), np.asarray(model.box_max, np.float64)])
        self.diagonal = float(np.linalg.norm(self.box[1] - self.box[0]))
        self.first = next((camera for camera in source.cameras if camera.split == "test"),
                          source.cameras[0] if source.cameras else None)
        """The camera a new tab starts at: the first test camera."""
        self._draw_scene()
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    # --- the shared scene -------------------------------------------------------------------

    def _draw_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction(f"+{self.source.up_axis}")
        scene.add_box("/scene_box", color=(200, 40, 40), dimensions=tuple(self.box[1] - self.box[0]),
                      wireframe=True, position=tuple(0.5 * (self.box[0] + self.box[1])))
        if self.first is not None:
            pose = self.first.camera_to_world
            start = self.server.initial_camera
            start.fov = viewpoints.vertical_fov(self.first.intrinsics)
            start.position = pose[:3, 3]
            start.look_at = pose[:3, 3] - pose[:3, 2] * np.linalg.norm(pose[:3, 3] - 0.5 * (self.box[0] + self.box[1]))
            start.up = pose[:3, 1]

    # --- tabs -----------------------------------------------------------------------------------

    def _draw_frustums(self, tab: Tab) -> None:
        """The dataset's cameras in ``tab``'s scene (each tab hides the one it stands at)."""
        for camera in self.source.cameras:
            wxyz, position = viewpoints.viser_pose(camera.camera_to_world)
            frustum = tab.client.scene.add_camera_frustum(
                f"/cameras/{camera.split}/{camera.index}", fov=viewpoints.vertical_fov(camera.intrinsics),
                aspect=camera.intrinsics.width / camera.intrinsics.height, scale=FRUSTUM_SCALE * self.diagonal,
                thickness=0.002 * self.diagonal, color=SPLIT_COLOURS.get(camera.split, (20, 20, 20)),
                image=self._thumbnail(camera), wxyz=wxyz, position=position)
            frustum.on_click(lambda event, camera=camera: self.jump(event.client, camera))
            tab.frustums[camera.name] = frustum

    def _thumbnail(self, camera: DatasetCamera) -> np.ndarray:
        if camera.name not in self._thumbnails:
            self._thumbnails[camera.name] = thumbnail(camera.image)
        return self._thumbnails[camera.name]

    def _follow_camera(self, tab: Tab, camera: DatasetCamera | None, viewpoint: viewpoints.Viewpoint) -> None:
        """Show that ``tab`` stands at ``viewpoint``, at dataset camera ``camera`` (None: at
        none): the camera list names it (or says "(free)", so that picking the camera again
        jumps back), and the frustums of the cameras within HIDE_WITHIN x the box's diagonal of
        the viewpoint are hidden, the others shown. Close up a frustum's image would cover the
        view: on a camera path (a test split's circle) the neighbours of the camera the tab
        stands at are a few hundredths of the diagonal away."""
        listed = camera.name if camera is not None else FREE
        if tab.panel["camera"].value != listed:
            tab.panel["camera"].value = listed
        position = viewpoint.camera_to_world[:3, 3]
        near = {dataset_camera.name for dataset_camera in self.source.cameras
                if np.linalg.norm(dataset_camera.camera_to_world[:3, 3] - position) < HIDE_WITHIN * self.diagonal}
        for name in tab.hidden ^ near:
            if name in tab.frustums:
                tab.frustums[name].visible = name not in near
        tab.hidden = near

    def _connect(self, client) -> None:
        tab = Tab(client)
        self._draw_frustums(tab)
        gui = client.gui
        names = [camera.name for camera in self.source.cameras]
        tab.panel["output"] = gui.add_dropdown("output", outputs.OUTPUTS, initial_value=outputs.COLOUR)
        tab.panel["depth"] = gui.add_dropdown("depth estimator", self.source.depth_estimators,
                                              initial_value=self.source.depth_estimators[0])
        tab.panel["camera"] = gui.add_dropdown("dataset camera", [FREE, *names],
                                               initial_value=self.first.name if self.first is not None else FREE)
        if self.source.mesh is not None:
            tab.panel["mesh"] = gui.add_checkbox("show the run's mesh", initial_value=False)
            tab.panel["mesh"].on_update(lambda _: self._show_mesh(tab))
        tab.panel["metrics"] = gui.add_markdown("")
        tab.panel["frame"] = gui.add_markdown("frame: waiting for the browser's camera")
        for key in ("output", "depth"):
            tab.panel[key].on_update(lambda _, tab=tab: self._changed(tab))
        tab.panel["camera"].on_update(lambda _, tab=tab: self._picked_camera(tab))
        client.camera.on_update(lambda camera, tab=tab: self._camera_moved(tab, camera))
        tab.jumped_to = self.first
        with self.lock:
            self.tabs[client.client_id] = tab
        # viser calls this after the tab's first camera message, on another thread, so that
        # message may have found no camera callback yet; its camera is read here.
        self._camera_moved(tab, client.camera)

    def _disconnect(self, client) -> None:
        with self.lock:
            self.tabs.pop(client.client_id, None)

    def _changed(self, tab: Tab) -> None:
        with self.lock:
            tab.generation += 1
            tab.changed_at = time.monotonic()
        self.wake.set()

    def _camera_moved(self, tab: Tab, camera) -> None:
        viewpoint = viewpoints.Viewpoint(viewpoints.camera_to_world_from_viser(camera.wxyz, camera.position),
                                         float(camera.fov), int(camera.image_width), int(camera.image_height))
        with self.lock:
            previous, tab.viewpoint = tab.viewpoint, viewpoint
        if (previous is None or not np.array_equal(previous.camera_to_world, viewpoint.camera_to_world)
                or (previous.fov_y, previous.width, previous.height) != (viewpoint.fov_y, viewpoint.width,
                                                                        viewpoint.height)):
            self._changed(tab)

    def _picked_camera(self, tab: Tab) -> None:
        name = tab.panel["camera"].value
        camera = next((camera for camera in self.source.cameras if camera.name == name), None)
        if camera is not None and camera is not self.at_dataset_camera(tab):
            self.jump(tab.client, camera)

    def jump(self, client, camera: DatasetCamera) -> None:
        """Move ``client``'s camera to dataset camera ``camera`` (its pose and field of view)."""
        wxyz, position = viewpoints.viser_pose(camera.camera_to_world)
        with self.lock:
            tab = self.tabs.get(client.client_id)
            if tab is not None:
                tab.jumped_to = camera
        with client.atomic():
            client.camera.fov = viewpoints.vertical_fov(camera.intrinsics)
            client.camera.position = position
            client.camera.wxyz = wxyz
        if tab is not None:
            self._changed(tab)

    def _show_mesh(self, tab: Tab) -> None:
        import trimesh

        shown = tab.panel["mesh"].value
        if shown and "mesh_handle" not in tab.panel:
            mesh = self.source.mesh
            tab.panel["mesh_handle"] = tab.client.scene.add_mesh_trimesh(
                "/mesh", trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=mesh.colours, process=False))
        if "mesh_handle" in tab.panel:
            tab.panel["mesh_handle"].visible = shown
        self._changed(tab)  # the next frame goes without its depth, so the mesh is drawn over it

    def at_dataset_camera(self, tab: Tab) -> DatasetCamera | None:
        """The dataset camera ``tab`` was moved to, while its camera is still there (else None)."""
        camera, viewpoint = tab.jumped_to, tab.viewpoint
        if camera is None or viewpoint is None:
            return None
        offset = np.abs(viewpoint.camera_to_world[:3] - camera.camera_to_world[:3])
        if offset[:, 3].max() > SAME_POSE * self.diagonal or offset[:, :3].max() > SAME_POSE:
            return None
        return camera

    def _truth(self, camera: DatasetCamera) -> outputs.GroundTruth | None:
        if camera.name not in self._truths:
            self._truths[camera.name] = camera.ground_truth()
        return self._truths[camera.name]

    # --- frames -----------------------------------------------------------------------------

    def refresh(self) -> None:
        """The model changed (training): every tab's frame is re-rendered at its level."""
        with self.lock:
            self.model_version += 1
        self.wake.set()

    def _next_level(self, tab: Tab, now: float) -> int | None:
        """The level ``tab``'s next frame should have, or None when it needs none now."""
        if tab.viewpoint is None:
            return None
        top = self._top_level(tab.viewpoint)
        if tab.done_generation != tab.generation:
            return 0
        if tab.last is not None and tab.last.model_version != self.model_version:
            return tab.done_level
        if tab.done_level < top and now - tab.changed_at >= REST_SECONDS:
            return tab.done_level + 1
        return None

    @staticmethod
    def _sides(viewpoint: viewpoints.Viewpoint) -> list[int]:
        """The longer side (pixels) of each level's frames for ``viewpoint``: the LEVELS up to
        LAST_STEP of the canvas's longer side, then the canvas itself (a level barely smaller
        than the canvas would cost nearly as much as the canvas and show little more)."""
        longer = max(viewpoint.width, viewpoint.height)
        return [side for side in LEVELS if side <= LAST_STEP * longer] + [longer]

    def _top_level(self, viewpoint: viewpoints.Viewpoint) -> int:
        """The level whose frames have the canvas's size."""
        return len(self._sides(viewpoint)) - 1

    def pending(self) -> bool:
        """Whether some tab needs a frame now."""
        now = time.monotonic()
        with self.lock:
            return any(self._next_level(tab, now) is not None for tab in self.tabs.values())

    def render_next(self) -> bool:
        """Render the next frame some tab needs (the one whose change is oldest) and send it;
        False when none needs one. A frame made stale while it renders is dropped."""
        now = time.monotonic()
        with self.lock:
            wanted = [(tab.changed_at, id(tab), tab, level) for tab in self.tabs.values()
                      if (level := self._next_level(tab, now)) is not None]
            if not wanted:
                return False
            _, _, tab, level = min(wanted)
            generation, viewpoint, model_version = tab.generation, tab.viewpoint, self.model_version
            output, depth = tab.panel["output"].value, tab.panel["depth"].value
            camera = self.at_dataset_camera(tab)

        def before_chunk():
            if tab.generation != generation:
                raise Superseded

        self._follow_camera(tab, camera, viewpoint)
        truth = self._truth(camera) if camera is not None and output == outputs.DEPTH_ERROR else None
        if truth is not None:  # exactly the dataset view, at its full resolution, as depth-eval scores it
            pose, intrinsics, chunk = camera.camera_to_world, camera.intrinsics, self.source.chunk
        else:
            pose, intrinsics = viewpoint.camera_to_world, viewpoint.intrinsics(self._sides(viewpoint)[level])
            chunk = self.source.frame_chunk
        started = time.perf_counter()
        try:
            image = images.render_camera(self.source.model, pose, intrinsics, chunk, depth, before_chunk=before_chunk)
        except Superseded:
            return True
        seconds = time.perf_counter() - started
        metrics_line = ""
        if truth is not None:
            shown, values = outputs.error_picture(image, truth)
            metrics_line = f"**{truth.name}** ({depth} depth): {outputs.format_metrics(values)}"
            level = self._top_level(viewpoint)
        elif output == outputs.DEPTH_ERROR:
            shown = outputs.picture(outputs.COLOUR, image, self.source.model.near, self.source.model.far)
            metrics_line = "depth error: pick a dataset camera (click a frustum or use the list); showing colour"
        else:
            shown = outputs.picture(output, image, self.source.model.near, self.source.model.far)
        with self.lock:
            if tab.generation != generation:
                return True
            tab.done_generation, tab.done_level = generation, level
            tab.last = Frame(output, intrinsics.width, intrinsics.height, seconds, level, model_version)
        mesh_shown = "mesh" in tab.panel and tab.panel["mesh"].value
        tab.client.scene.set_background_image(shown, format="jpeg", jpeg_quality=90,
                                              depth=None if mesh_shown else outputs.compositing_depth(image))
        if metrics_line != tab.metrics_line:
            tab.panel["metrics"].content, tab.metrics_line = metrics_line, metrics_line
        tab.panel["frame"].content = (f"frame: {1000 * seconds:.0f} ms at {intrinsics.width}x{intrinsics.height} "
                                      f"(level {level + 1}/{self._top_level(viewpoint) + 1})")
        return True
