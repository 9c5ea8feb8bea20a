"""Error hierarchy: every error the facade raises for bad input names the problem."""

from __future__ import annotations

__all__ = ["UrbanLightError", "InputError", "ShapeError", "CheckpointError", "check_shape"]


class UrbanLightError(Exception):
    """Base class of urbanlight's errors."""


class InputError(UrbanLightError, ValueError):
    """Bad input from a caller (maps to HTTP 422)."""


class ShapeError(InputError):
    """A tensor or list of the wrong shape."""


class CheckpointError(UrbanLightError):
    """A checkpoint file that is corrupt, of another format or mismatched with its config."""


def check_shape(x, shape: list, name: str = "tensor") -> None:
    """Raise ShapeError unless ``x.shape`` matches ``shape`` (ints are fixed, strings match anything).

    Example:
        >>> import torch
        >>> check_shape(torch.zeros(2, 16), ["B", 16], "z_sky")
    """
    got = tuple(x.shape)
    if len(got) != len(shape) or any(isinstance(s, int) and s != g for s, g in zip(shape, got)):
        want = "(" + ", ".join(str(s) for s in shape) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {got}")
