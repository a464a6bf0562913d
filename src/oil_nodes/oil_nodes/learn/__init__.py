"""Learning policies from datasets, ROS-free: BC, COIL, DWBC, BCND.

The algorithms, one module each, read top to bottom beside their papers:
  ``bc``      BC on all / expert-labelled / top-k% episodes
  ``coil``    curriculum offline imitation learning
  ``dwbc``    discriminator-weighted BC
  ``bcnd``    BC from noisy demonstrations
and what they are built from:
  ``policy``         the tanh-Gaussian policy and its ensemble, ``build_policy``, ``make_act_fn``
  ``preprocessing``  the observation normaliser and the action scaler
  ``config``         ``ConfigBase``, the typed, validated-once hyperparameters
  ``data``           the dataset on the device, minibatches per seed
  ``stacked``        batched seeds: K copies of a network as one model, and their Adam
  ``base``           ``AlgorithmBase``: seeds, state without pickle, progress

Every algorithm has a ``Config`` dataclass and a class with the same shape:

    algo = coil.COIL(dataset, coil.Config(num_trajectories=2), device="cpu", seed=0)
    metrics = algo.run(callback=print, should_stop=lambda: False)
    tensors, meta = algo.state_dict()      # resumable, bit for bit; no pickle
    algo.policy, algo.normalizer, algo.scaler   (+ algo.discriminator for DWBC)

``seeds=[0, 1, 2]`` instead of ``seed`` trains the three seeds together as one
batched model; ``algo.member(k)`` is seed k as a single run looks (what
``checkpoint.save_checkpoint`` takes), and seed k ends with the weights of a
single run of seed k.

``run`` trains to completion or until ``should_stop()`` is true; a new
instance given ``load_state_dict(tensors, meta)`` (per seed:
``load_state_dicts``) continues to exactly the weights an uninterrupted run of
the same seed ends with (same device type).
"""

from oil_nodes.learn.policy import EnsembleTanhGaussianPolicy, TanhGaussianPolicy, build_policy, make_act_fn
from oil_nodes.learn.preprocessing import ActionScaler, Normalizer

# name -> (module, class); BC's variants are its Config.variant.
ALGORITHMS = {"bc": ("bc", "BC"), "coil": ("coil", "COIL"), "dwbc": ("dwbc", "DWBC"), "bcnd": ("bcnd", "BCND")}


def algorithm_class(name: str) -> type:
    """The algorithm class of ``name`` (bc, coil, dwbc, bcnd)."""
    import importlib

    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}")
    module, cls = ALGORITHMS[name]
    return getattr(importlib.import_module(f"oil_nodes.learn.{module}"), cls)


__all__ = [
    "ALGORITHMS",
    "ActionScaler",
    "EnsembleTanhGaussianPolicy",
    "Normalizer",
    "TanhGaussianPolicy",
    "algorithm_class",
    "build_policy",
    "make_act_fn",
]


def _cpu_defaults() -> None:
    """Small MLPs run best on one intra-op thread. With torch's default (one
    per core) on a shared 2-core machine, a BC step took 62 ms instead of
    2.2 ms here (threads spin against other processes). OIL_TORCH_THREADS
    overrides."""
    import os

    import torch

    torch.set_num_threads(int(os.environ.get("OIL_TORCH_THREADS", "1")))
    # Subnormal floats cost the CPU a microcode assist per operation. DWBC's
    # zero-weighted samples leave some policy weights and Adam moments
    # subnormal, and its steps slowed from 7.5 to 12 ms over 4,000 steps here;
    # flushed to zero they stay flat. (No effect on what a policy computes.)
    torch.set_flush_denormal(True)


_cpu_defaults()
