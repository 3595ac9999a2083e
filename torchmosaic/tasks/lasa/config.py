"""The LASA task's config node, ``lasa`` (docs/lasa.md).

:class:`~torchmosaic.tasks.lasa.LasaTask` declares it in its ``config_nodes``;
:func:`check_config` is its share of :func:`~torchmosaic.config.validate` (the keys' form;
the file names are checked against the LASA files by
:func:`~torchmosaic.tasks.lasa.check_shapes`, before a run, as that needs the optional loader).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from torchmosaic._config import ConfigChecks

__all__ = ["LasaConfig", "LASA_NODES", "LASA_MOVED_KEYS", "check_lasa_keys"]

_LASA_SHAPES = ["Angle", "CShape", "Sine", "Worm", "Multi_Models_1"]


@dataclass
class LasaConfig:
    """The LASA handwriting task's own keys (``task=lasa``; docs/lasa.md).

    Parameters
    ----------
    shapes : list of str
        LASA files whose demonstrations form the pool (module discovery runs on all of
        them, without labels).
    heldout_index : int
        Which demonstration of each pattern (a shape, or a pattern of a Multi_Models file)
        is held out for the reproduction: its index among that pattern's demonstrations
        (``-1``: the last). The models train on the others.
    rate : float
        Resampling rate (Hz) of the demonstrations (:mod:`torchmosaic.data.lasa`), and so
        the rate of the reproduction's control loop: the mixer's period is ``1 / rate``.
    scale : list of float
        What the clustering divides ``[x, y, vx, vy]`` (mm, mm/s) by before soft-DTW.
    """

    shapes: list[str] = field(default_factory=lambda: list(_LASA_SHAPES))
    heldout_index: int = -1
    rate: float = 25.0
    scale: list[float] = field(default_factory=lambda: [10.0, 10.0, 10.0, 10.0])


#: the node of the app's config that the LASA task owns
LASA_NODES = {"lasa": LasaConfig}

#: LASA's keys that moved: old key -> (the key to set instead, why)
LASA_MOVED_KEYS = {f"task.{name}": (f"lasa.{name}", "LASA's keys have their own node, lasa")
              for name in ("shapes", "heldout_index", "rate", "scale")}


def check_lasa_keys(check: ConfigChecks, active: bool) -> None:
    """LASA's share of :func:`torchmosaic.config.validate`: the form of the ``lasa`` keys."""
    fail = check.fail
    shapes = check.get("lasa.shapes")
    if isinstance(shapes, str) or not list(shapes) or \
            not all(isinstance(x, str) and x for x in shapes):
        fail("lasa.shapes", "must be a non-empty list of LASA file names",
             "set lasa.shapes=[Angle,Sine]")
    twice = [name for i, name in enumerate(shapes) if name in list(shapes)[:i]]
    if twice:
        unique = list(dict.fromkeys(shapes))
        fail("lasa.shapes", f"lists {twice[0]!r} more than once: its demonstrations would "
             "be loaded twice, and a copy of each held-out one would be trained on",
             f"set lasa.shapes=[{','.join(unique)}]")
    index = check.get("lasa.heldout_index")
    if isinstance(index, bool) or not isinstance(index, int):
        fail("lasa.heldout_index", "must be an integer (-1: the last demonstration)",
             "set lasa.heldout_index=-1")
    check.positive("lasa.rate")
    scale = list(check.get("lasa.scale"))
    if len(scale) != 4 or any(isinstance(v, bool) or not isinstance(v, (int, float))
                              or not math.isfinite(v) or v <= 0 for v in scale):
        fail("lasa.scale", "must be 4 positive numbers (x, y in mm; vx, vy in mm/s)",
             "set lasa.scale=[10,10,10,10]")
