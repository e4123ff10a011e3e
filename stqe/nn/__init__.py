"""Neural networks: the vectorized critic ensemble and the tanh-Gaussian actor."""

from stqe.nn.actor import TanhGaussianActor
from stqe.nn.ensemble import EnsembleCritic, EnsembleLinear, EnsembleMLP

__all__ = ["EnsembleCritic", "EnsembleLinear", "EnsembleMLP", "TanhGaussianActor"]
