"""Study phantoms built once per test session (a build of P111 or P114 with its plan geometry
takes a minute or two on two cores), shared by test_phantom.py and test_plan_geometry.py. Read
them, do not change them; :func:`forget` frees them (test_plan_geometry.py does, when done)."""

from __future__ import annotations

_BUILT: dict[str, tuple] = {}


def built(name: str) -> tuple:
    """(phantom config, phantom, plan geometry) of phantom ``name``, built on first use."""
    if name not in _BUILT:
        from ipao.core.config import load_phantom_config
        from ipao.dose.plan_geometry import build_plan_geometry
        from ipao.model.phantom import build_phantom
        cfg = load_phantom_config(name)
        ph = build_phantom(cfg)
        _BUILT[name] = (cfg, ph, build_plan_geometry(ph, cfg))
    return _BUILT[name]


def forget() -> None:
    """Free the phantoms (and their cached phase densities)."""
    _BUILT.clear()
