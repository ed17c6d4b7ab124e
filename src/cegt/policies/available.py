"""Kept for older imports: the built-in policies are the explicit table `registry.BUILTINS`."""

from .registry import BUILTINS

__all__ = ["BUILTINS"]
