"""System models shared by every stage: data files compiled to Numba functions."""

from .errors import SystemFileError
from .model import BUILTIN, Effect, Param, System, load_system

__all__ = ["BUILTIN", "Effect", "Param", "System", "SystemFileError", "load_system"]
