"""The `taichi-quad` command line (`main`); one module per command."""
from .main import main

__all__ = ["main"]
