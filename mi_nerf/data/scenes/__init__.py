"""Built-in procedural scenes for dataset generation (Z-up, objects only, no sensor).

>>> from mi_nerf import scenes
>>> scene = scenes.get("blocks")
>>> scene_dict = scene.build()   # add a sensor and an integrator, then mi.load_dict
"""

from __future__ import annotations

from mi_nerf.data.scenes import blocks, checker, glass, glossy, plant, sphere, wires
from mi_nerf.data.scenes.common import BuiltinScene

SCENES: dict[str, BuiltinScene] = {
    module.SCENE.name: module.SCENE for module in (sphere, blocks, plant, glossy, glass, wires, checker)
}
DEFAULT_SCENE = "blocks"


class UnknownSceneError(ValueError, KeyError):
    """Raised by :func:`get` for a name that is not a built-in scene."""

    def __str__(self) -> str:
        return str(self.args[0])


def get(name: str) -> BuiltinScene:
    """The built-in scene called ``name``; raises :class:`UnknownSceneError` (a ValueError) otherwise."""
    try:
        return SCENES[name]
    except KeyError:
        raise UnknownSceneError(f"unknown scene {name!r}; valid scenes: {', '.join(SCENES)}") from None


__all__ = ["BuiltinScene", "DEFAULT_SCENE", "SCENES", "UnknownSceneError", "get"]
