"""The compiled tracer and OpenVDB I/O (C++ core in ``renderer/src``, bound in ``bindings.cpp``)."""

from sdfbake.renderer import _core

__all__ = ["_core"]
