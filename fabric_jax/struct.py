"""The package's container convention: frozen dataclasses that are JAX pytrees (flax.struct style).

    from fabric_jax import struct

    @struct.dataclass
    class Policy:
        alphas: Any   # (..., K, S) float32
        actions: Any  # (..., K) int32
        name: str = struct.static_field(default="")  # metadata: part of the treedef, not traced

- ``dataclass`` makes the class a frozen dataclass (``eq=False`` by default: fields hold arrays),
  registers it with ``jax.tree_util.register_dataclass`` (data fields are leaves, fields made with
  ``static_field`` are metadata, hashed into the treedef and compared by jit's cache), and adds
  ``replace(**changes)`` (``dataclasses.replace``) unless the class defines its own.
- Shapes go in a comment on each field (``# (A, S, S) float32``), or the class docstring.
- A data field may hold ``None`` (an empty subtree) or a nested pytree.

This module imports jax: the JAX-free runtime (``fabric_jax.runtime``) must not import it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["dataclass", "static_field", "field", "is_static", "take"]

_T = TypeVar("_T")
_STATIC = "static"


def static_field(**kwargs) -> Any:
    """A metadata field (``dataclasses.field`` arguments): not a pytree leaf, must be hashable."""
    metadata = dict(kwargs.pop("metadata", None) or {})
    metadata[_STATIC] = True
    return dataclasses.field(metadata=metadata, **kwargs)


def field(**kwargs) -> Any:
    """A data field with ``dataclasses.field`` arguments (default, default_factory, repr...)."""
    return dataclasses.field(**kwargs)


def is_static(f: dataclasses.Field) -> bool:
    """Whether a dataclass field was declared with ``static_field``."""
    return bool(f.metadata.get(_STATIC, False))


def _replace(self, **changes):
    """A copy with ``changes`` applied (``dataclasses.replace``: ``__post_init__`` runs again)."""
    return dataclasses.replace(self, **changes)


def dataclass(cls: type[_T] | None = None, *, eq: bool = False, repr: bool = True,
              kw_only: bool = False) -> Any:
    """Frozen dataclass registered as a JAX pytree; usable as ``@dataclass`` or ``@dataclass(eq=True)``."""

    def wrap(c: type[_T]) -> type[_T]:
        if "replace" not in c.__dict__:
            c.replace = _replace
        dc = dataclasses.dataclass(frozen=True, eq=eq, repr=repr, kw_only=kw_only)(c)
        fields = dataclasses.fields(dc)
        data = [f.name for f in fields if not is_static(f)]
        meta = [f.name for f in fields if is_static(f)]
        jax.tree_util.register_dataclass(dc, data_fields=data, meta_fields=meta)
        return dc

    if cls is None:
        return wrap
    return wrap(cls)


def take(tree, idx, device: bool = False):
    """Entries ``idx`` (an int or an index array into the leading axis) of every leaf of a stacked pytree,
    indexed with numpy on the host: no eager gather program to compile per leaf shape and index. Leaves come
    back as numpy arrays, or as device arrays with ``device=True`` (one transfer per leaf)."""
    idx = np.asarray(idx)
    if device:
        return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[idx]), tree)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[idx], tree)
