"""Which object ``--object`` names: a built-in one (``builtin_objects.py``) by its name, or a
user's folder holding ``object.json`` (``objects.py``)."""

from __future__ import annotations

from pathlib import Path

from .builtin_objects import BUILT_IN, builtin
from .objects import ObjectError, SceneObject, load

DEFAULT_OBJECT = "milk-pack"


def resolve(spec) -> SceneObject:
    """``--object``: a built-in name, a folder holding ``object.json``, or that file itself (or
    a ``SceneObject``, returned as it is); ObjectError otherwise."""
    if isinstance(spec, SceneObject):
        return spec
    if spec is None:
        spec = DEFAULT_OBJECT
    text = str(spec)
    if text in BUILT_IN:
        return builtin(text)
    path = Path(text).expanduser()
    if path.is_dir():
        path = path / "object.json"
    elif not path.exists() and ("/" not in text and not text.endswith(".json")):
        raise ObjectError(f"--object {text!r} is neither a built-in object ({', '.join(BUILT_IN)}) nor a folder; "
                          f"give one of those names or a folder holding object.json (README: bring your own object)")
    return load(path)
