"""The training objectives, one file each: CLfD (:mod:`clfd.methods.clfd`, the paper's), TCN,
CMC and TCC. Each file holds the method's settings class, what it trains beside the encoder,
what one epoch samples, how many views a sample has and its loss (:class:`Method`).

Adding a method is one new file with a :class:`Method` subclass (or :class:`PairMethod`, for
an objective on view pairs) and one line in :data:`METHODS` below: ``clfd train --method
NAME`` then trains it, :class:`clfd.config.TrainConfig` has a field of its settings (one flag
per setting, named by its ``flag``), checkpoints carry what its :meth:`Method.state` returns,
and evaluation, ``clfd embed`` and ``clfd reproduce --methods`` take it like the others.
"""

from clfd.methods.base import Method, PairMethod
from clfd.methods.clfd import CLfD, CLfDSettings
from clfd.methods.cmc import CMC, CMCSettings
from clfd.methods.tcc import TCC, TCCSettings
from clfd.methods.tcn import TCN, TCNSettings

__all__ = [
    "METHODS",
    "CLfDSettings",
    "CMCSettings",
    "Method",
    "PairMethod",
    "TCCSettings",
    "TCNSettings",
]

METHODS: dict[str, type[Method]] = {
    CLfD.name: CLfD,
    TCN.name: TCN,
    CMC.name: CMC,
    TCC.name: TCC,
}
