"""The flat configuration of run folders written before the config was nested.

Such a ``config.json`` names its keys flat (``depth``, ``gamma``, ``step_size``,
``hash_levels``, ...) and its field ``'nerf'`` or ``'hash'``; :func:`nested_form` maps it to
the nested table that :func:`mi_nerf.config.from_dict` builds a TrainConfig from. The old
names also serve the hint of an unknown ``--set`` key (``depth`` -> ``field.mlp_depth``).

This module imports nothing of mi_nerf.config (which imports it): the field kinds' keys and
the top-level keys come in as arguments.
"""

from __future__ import annotations

import dataclasses

from mi_nerf.errors import UserError

# Flat name of the configuration before it was nested -> (group, key).
LEGACY_NAMES: dict[str, tuple[str, str]] = {
    "depth": ("field", "mlp_depth"), "width": ("field", "width"), "skip_layer": ("field", "skip_layer"),
    "direction_width": ("field", "direction_width"), "position_frequencies": ("field", "position_frequencies"),
    "direction_frequencies": ("field", "direction_frequencies"),
    "density_activation": ("field", "density_activation"),
    "hash_levels": ("field", "levels"), "hash_table_log2": ("field", "table_size_log2"),
    "hash_base_resolution": ("field", "base_resolution"), "hash_finest_resolution": ("field", "finest_resolution"),
    "iterations": ("optimisation", "iterations"), "learning_rate": ("optimisation", "learning_rate"),
    "schedule": ("optimisation", "schedule"), "gamma": ("optimisation", "lr_decay"),
    "step_size": ("optimisation", "decay_steps"),
    **{name: ("sampling", name) for name in ("rays_per_step", "samples_coarse", "samples_fine", "foreground_weight",
                                            "grid_resolution", "grid_update_every", "grid_warmup", "grid_threshold",
                                            "grid_decay", "termination_threshold", "size_to_scene")},
    **{name: ("logging", name) for name in ("log_every", "validate_every", "validation_views", "checkpoint_every")},
}
# The old field names -> today's field kinds.
LEGACY_FIELD_KINDS = {"nerf": "mlp", "hash": "hash"}


def is_flat(stored: dict) -> bool:
    """Whether a stored config is the flat form (its ``field`` a kind name, not a table)."""
    return isinstance(stored.get("field"), str)


def nested_form(stored: dict, source: str, field_kinds: dict[str, type], top_level: tuple[str, ...]) -> dict:
    """The nested table of a flat stored config: old names mapped by :data:`LEGACY_NAMES`,
    the ``top_level`` keys kept, and field keys that did not apply to the stored field
    dropped, as they were ignored (``field_kinds``: kind -> its config dataclass). The old
    hash field used ``width`` for both of its MLPs' widths."""
    kind = LEGACY_FIELD_KINDS.get(stored["field"])
    if kind is None:
        raise UserError(f"{source}: unknown field {stored['field']!r}")
    nested: dict = {"field": {"kind": kind}}
    for name, value in stored.items():
        if name in top_level:
            nested[name] = value
        elif name in LEGACY_NAMES:
            group, key = LEGACY_NAMES[name]
            nested.setdefault(group, {})[key] = value
    width = nested["field"].get("width")
    applies = {"kind", *(item.name for item in dataclasses.fields(field_kinds[kind]))}
    nested["field"] = {key: value for key, value in nested["field"].items() if key in applies}
    if kind == "hash" and width is not None:
        nested["field"].update(hidden_width=width, colour_width=width)
    return nested
