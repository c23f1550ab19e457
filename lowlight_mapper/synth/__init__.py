"""Synthetic dark construction site (site, path, renderer, generator) and the low-light camera model.

* :func:`make_site` / :class:`SiteConfig` — the procedural site (``site.py``).
* :func:`generate` — render a recording with ground truth (``lowlight-mapper synth``).
* :func:`darken_frame`, :func:`darken_sequence`, :class:`DarkenParams` — the low-light camera
  model (``lowlight-mapper darken``).
"""

from .darken import LEVELS, DarkenParams, darken_frame, darken_sequence, exposure_schedule, params_for_level
from .generate import generate
from .site import SiteConfig, make_site

__all__ = ["LEVELS", "DarkenParams", "darken_frame", "darken_sequence", "exposure_schedule", "params_for_level",
           "generate", "SiteConfig", "make_site"]
