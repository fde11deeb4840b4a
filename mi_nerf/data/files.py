"""Image and depth file I/O, all writes atomic (temporary file in the same folder + rename).

A temporary is named ``.NAME.PID.XXXXXXXX.tmpSUFFIX``; one whose process is gone (killed
mid-write) is removed by the next write of the same file (:func:`remove_stale_temporaries`).

- PNG: 8-bit RGBA (or RGB), through imageio.
- EXR: float32 channels through the OpenEXR 3.x API. (imageio has no EXR backend here and
  silently writes a TIFF under an .exr name, so it is never used for EXR.)
"""

from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from mi_nerf.errors import UserError, fault_point, first_line


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True


def owner_pid(name: str, prefix: str) -> int | None:
    """The process id in a hidden name ``PREFIX`` + PID + ``.rest`` or ``-rest`` (a temporary,
    a staging folder, a folder moved aside), or None when it has none."""
    pid = name[len(prefix):].split(".", 1)[0].split("-", 1)[0]
    return int(pid) if pid.isdigit() else None


def remove_stale_temporaries(path: Path) -> None:
    """Delete the temporaries of ``path`` (``.NAME.PID.*.tmpSUFFIX``, :func:`atomic_path`) whose
    writer process no longer runs: what a writer killed mid-write left behind."""
    prefix = f".{path.name}."
    for stale in path.parent.glob(f"{glob.escape(prefix)}*.tmp{glob.escape(path.suffix)}"):
        pid = owner_pid(stale.name, prefix)
        if pid is not None and not process_alive(pid):
            stale.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path next to ``path``; rename it onto ``path`` only on success. Stale
    temporaries of ``path`` are removed first (:func:`remove_stale_temporaries`)."""
    path = Path(path)
    remove_stale_temporaries(path)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp" + path.suffix,
                                         dir=path.parent)
    os.close(handle)
    try:
        yield Path(temporary)
        os.chmod(temporary, 0o666 & ~_umask())  # mkstemp makes 0600 files
        fault_point("write")
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically."""
    with atomic_path(path) as temporary:
        temporary.write_text(text)


def json_ready(value):
    """``value`` with non-finite floats replaced by None (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, value) -> None:
    """Write ``value`` as indented, strict JSON (NaN and inf become null), atomically."""
    write_text(path, json.dumps(json_ready(value), indent=2, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike) -> dict:
    """Read a JSON object, with a one-line error naming the file when it is missing or corrupt."""
    path = Path(path)
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise UserError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(value, dict):
        raise UserError(f"{path}: expected a JSON object at the top level")
    return value


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an (H, W, 3|4) uint8 image, or a float image in [0, 1] (rounded), as PNG."""
    import imageio.v3 as iio

    if image.dtype != np.uint8:
        image = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    with atomic_path(path) as temporary:
        iio.imwrite(temporary, image, extension=".png")


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG (or any 8-bit image imageio knows) as float32 (H, W, 4) in [0, 1].

    RGB images get alpha 1; grey images are repeated into RGB.
    """
    import imageio.v3 as iio

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: image file not found")
    try:
        image = np.asarray(iio.imread(path, plugin="pillow"))
    except Exception as error:  # Pillow raises several types for corrupt files
        raise UserError(f"{path}: cannot read image ({first_line(error)})") from None
    if image.dtype == np.uint16:
        image = image.astype(np.float32) / 65535.0
    else:
        image = image.astype(np.float32) / 255.0
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[-1] in (1, 2):
        image = np.concatenate([np.repeat(image[..., :1], 3, -1), image[..., 1:]], axis=-1)
    if image.shape[-1] == 3:
        image = np.concatenate([image, np.ones_like(image[..., :1])], axis=-1)
    return image


def png_has_alpha(path: str | os.PathLike) -> bool:
    """Whether an image file has an alpha channel (reads the header only)."""
    from PIL import Image

    with Image.open(path) as image:
        return "A" in image.getbands() or "transparency" in image.info


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray]) -> None:
    """Write float32 (H, W) channels, e.g. {"Z": depth, "A": mask}, to an EXR file."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    pixels = {name: np.ascontiguousarray(value, dtype=np.float32) for name, value in channels.items()}
    with atomic_path(path) as temporary:
        with OpenEXR.File(header, pixels) as exr:
            exr.write(str(temporary))


def read_exr(path: str | os.PathLike, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read an EXR file's channels as float32 (H, W) arrays, checking ``required`` exist."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: EXR file not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = {name: np.array(channel.pixels, dtype=np.float32)
                        for name, channel in exr.channels().items()}
    except Exception as error:  # OpenEXR raises RuntimeError/OSError variants
        raise UserError(f"{path}: cannot read EXR ({first_line(error)})") from None
    missing = [name for name in required if name not in channels]
    if missing:
        raise UserError(f"{path}: EXR lacks channel(s) {', '.join(missing)} "
                        f"(has {', '.join(sorted(channels)) or 'none'})")
    return channels


def srgb_from_linear(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1), element-wise on values in [0, 1]."""
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)


def linear_from_srgb(encoded: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_from_linear`."""
    encoded = np.clip(encoded, 0.0, 1.0)
    return np.where(encoded <= 0.04045, encoded / 12.92, np.power((encoded + 0.055) / 1.055, 2.4))


def make_output_folder(path: str | os.PathLike) -> Path:
    """Create the output folder ``path`` (and its parents), or fail with a one-line UserError."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path}: exists and is not a folder; choose another --out")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{path}: cannot create the output folder ({error.strerror or error})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise UserError(f"{path}: the output folder is not writable")
    return path


def staging_directory(destination: Path) -> Path:
    """A new hidden folder beside ``destination`` to assemble it in: ``.NAME.partial-PID-XXXX``
    (:func:`recover_directory` removes it once its process is gone)."""
    return Path(tempfile.mkdtemp(prefix=f".{destination.name}.partial-{os.getpid()}-", dir=destination.parent))


def recover_directory(destination: Path) -> None:
    """Undo what a killed :func:`replace_directory` or assembly left beside ``destination``:
    a folder moved aside (``.NAME.old-PID``) goes back when ``destination`` is missing (the kill
    came between the two renames) and is deleted otherwise; staging folders
    (:func:`staging_directory`) of processes that are gone are deleted."""
    for kind in ("old", "partial"):
        prefix = f".{destination.name}.{kind}-"
        for left in destination.parent.glob(f"{glob.escape(prefix)}*"):
            pid = owner_pid(left.name, prefix)
            if pid is None or process_alive(pid):
                continue
            if kind == "old" and not destination.exists():
                os.replace(left, destination)
            else:
                shutil.rmtree(left, ignore_errors=True)


def replace_directory(source: Path, destination: Path) -> None:
    """Move the finished folder ``source`` onto ``destination``, replacing what was there.

    The old folder is first renamed aside, so at every moment ``destination`` is either the
    complete old folder or the complete new one, or (killed between the two renames) missing
    with the old one beside it, which :func:`recover_directory` puts back.
    """
    trash = None
    if destination.exists():
        trash = destination.with_name(f".{destination.name}.old-{os.getpid()}")
        os.replace(destination, trash)
    fault_point("swap")
    os.replace(source, destination)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
