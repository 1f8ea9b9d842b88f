"""The lung texture seen by the dose engine's ray tracing (ipao.dose.depth_spread)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ipao.core.config import load_phantom_config
from ipao.core.errors import IpaoError
from ipao.dose.depth_spread import depth_spread
from ipao.dose.plan_geometry import plan_config
from ipao.model.anatomy import with_lung_texture
from ipao.model.phantom import build_phantom


@pytest.fixture(scope="module")
def tiny_cfg():
    cfg = load_phantom_config("tiny")
    # tiny's 0.4 cm voxels resolve integral scales from 0.71 cm
    return dataclasses.replace(cfg, anatomy={**cfg.anatomy, "lung_texture_length_cm": 0.8})


def test_depth_spread_grows_with_the_texture_sd(tiny_cfg):
    """The texture reaches the WEPL of the target: the spread it adds is proportional to sd
    (same seed, log-normal field, RSP nearly linear in density around lung), and of the order
    the texture's formula predicts (below it: neighbouring rays share texture, and the density
    is sampled on the voxel grid)."""
    smooth = build_phantom(tiny_cfg)
    angles = plan_config(tiny_cfg).gantry_deg
    ref = smooth.reference_phase
    lo = depth_spread(smooth, build_phantom(with_lung_texture(tiny_cfg, 0.1)), angles, ref)
    hi = depth_spread(smooth, build_phantom(with_lung_texture(tiny_cfg, 0.2)), angles, ref)
    for a, b in zip(lo, hi, strict=True):
        assert a["lung_path_cm_median"] > 1.0            # the rays cross lung
        assert a["wepl_spread_cm"] > 0.005
        np.testing.assert_allclose(b["wepl_spread_cm"] / a["wepl_spread_cm"], 2.0, rtol=0.08)
        assert 0.3 < b["spread_ratio"] < 1.3, b
    with pytest.raises(IpaoError, match="no lung texture"):
        depth_spread(smooth, smooth, angles, ref)
