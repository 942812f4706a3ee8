"""The global backend (``backend="global"``): followers' KKT conditions as SOS1 sets, by SCIP."""

from .backend import GlobalBackend

__all__ = ["GlobalBackend"]
