"""What every algorithm of ``oil_nodes.learn`` shares: the device, the seeds,
the state without pickle, progress reports.

One run trains one or more seeds of one algorithm and configuration
(``seeds=[0, 1, 2]``; ``seed=3`` is ``seeds=[3]``) as one batched model
(``stacked.Stack``). Each seed has its own initialisation (``seeded_init``
from (seed, salt)), its own ``torch.Generator`` for minibatches, its own
optimiser state and loop state (``self.states[k]``), so seed k of a batched
run computes what the single run of seed k computes. ``member(k)`` is seed k
as a single run looks to the rest of oil (``checkpoint.save_checkpoint``
takes it): its policy (and discriminator), normaliser, scaler, config, seed,
state and ``state_dict``.

``member_state_dict(k)`` is seed k's whole training state as (tensors, JSON
meta), no pickle anywhere; it is the same as a single run's, so a seed
stopped in a batched run can be resumed alone, or with others
(``load_state_dicts``).
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from oil_nodes.learn.config import ConfigBase
from oil_nodes.learn.data import TransitionData
from oil_nodes.learn.preprocessing import ActionScaler, Normalizer
from oil_nodes.learn.stacked import Adam, Stack
from oil_nodes.learn.vision import encoder_config


def seeded_init(seed: int, build: Callable[[], nn.Module]) -> nn.Module:
    """Build a module with CPU RNG seeded by ``seed``, leaving the global RNG as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        return build()


def set_deterministic(device: torch.device) -> None:
    """Ask torch for deterministic kernels (cheap for these MLPs); on CUDA,
    cuBLAS needs a fixed workspace for that."""
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, Tensor):
        return v.item()
    return v


def _adam_meta(meta: dict[str, Any], prefix: str, tensors: dict[str, Tensor]) -> dict[str, Any]:
    """Optimizer meta as ``stacked.Adam`` writes it; resumable checkpoints written
    before batched seeds hold torch.optim.Adam's state_dict instead."""
    if "param_groups" not in meta:
        return meta
    group = meta["param_groups"][0]
    steps = {v.get("step") if v.get("step") != "tensor" else float(tensors[f"{prefix}.{i}.step"])
             for i, v in meta["state"].items()}
    return {"kind": "adam", "step": int(steps.pop()) if steps else 0, "lr": group["lr"], "betas": group["betas"],
            "weight_decay": group["weight_decay"], "eps": group["eps"], "params": len(group["params"])}


class Member:
    """Seed k of a run, as a single run looks to checkpoints and ranking."""

    def __init__(self, algorithm: AlgorithmBase, k: int):
        self.algorithm, self.k = algorithm, int(k)
        self.name, self.config = algorithm.name, algorithm.config
        self.normalizer, self.scaler = algorithm.normalizer, algorithm.scaler
        self.dataset_id = algorithm.dataset_id
        self.seed = algorithm.seeds[self.k]

    @property
    def state(self) -> dict[str, Any]:
        return self.algorithm.states[self.k]

    @property
    def policy(self) -> nn.Module:
        return self.algorithm.member_policy(self.k)

    @property
    def discriminator(self) -> nn.Module | None:
        return self.algorithm.member_module("discriminator", self.k)

    def state_dict(self) -> tuple[dict[str, Tensor], dict[str, Any]]:
        return self.algorithm.member_state_dict(self.k)

    def metrics(self) -> dict[str, Any]:
        return self.algorithm.metrics(self.k)


class AlgorithmBase:
    """What the algorithms share. A subclass sets ``name``, ``Config``, builds
    its batched modules (``_stack``) and optimisers in ``__init__`` (after
    ``super().__init__``) and lists them in ``_stacks``/``_optimizers`` (an
    optimiser is named after the stack it steps); seed k's loop state lives
    in ``self.states[k]`` (a JSON-able dict). ``member_state_dict`` /
    ``load_member_state_dict`` then cover everything needed to continue bit
    for bit. ``seed``, ``state``, ``policy`` (a plain copy) and ``state_dict`` are those of
    the first seed (of the only one, in a single run)."""

    name = "base"
    Config: type = ConfigBase
    shared_schedule = True  # every seed steps together (COIL's seeds follow their own curricula: False)

    def __init__(self, dataset: Any, config: Any = None, device: str | torch.device = "cpu", seed: int = 0,
                 seeds: Sequence[int] | None = None):
        if config is None:
            config = self.Config()
        elif isinstance(config, dict):
            config = self.Config.from_dict(config)
        if not isinstance(config, self.Config):
            raise TypeError(f"{self.name}: config must be a {self.Config.__qualname__} or a dict, got {type(config).__name__}")
        self.config = config
        self.device = torch.device(device)
        self.seeds = [int(s) for s in (seeds if seeds is not None else [seed])]
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"{self.name}: seeds must be one or more distinct integers, got {list(self.seeds)}")
        if getattr(config, "deterministic", True):
            set_deterministic(self.device)
        self.dataset_id = getattr(dataset, "id", "")
        self.normalizer = self._make_normalizer(dataset)
        self.scaler = ActionScaler.from_spec(dataset.spec)
        cameras = tuple(getattr(dataset.spec, "cameras", ()))
        self.encoder = encoder_config(cameras, self.normalizer.dim, config)  # None without cameras
        self.data = TransitionData(dataset, self.normalizer, self.scaler, self.device,
                                   getattr(config, "shift_pad", 0) if cameras else 0)
        if self.data.num_episodes == 0 or len(self.data) == 0:
            raise ValueError(f"{self.name}: the dataset has no transitions")
        self.generators = [torch.Generator(device=self.device) for _ in self.seeds]
        for g, s in zip(self.generators, self.seeds):
            g.manual_seed(s)
        self.states: list[dict[str, Any]] = [{"step": 0, "elapsed_s": 0.0, "done": False} for _ in self.seeds]
        self.member_losses: list[dict[str, float]] = [{} for _ in self.seeds]

    # -- the first seed, as a single run has it ----------------------------------
    @property
    def size(self) -> int:
        """K, the number of seeds trained together."""
        return len(self.seeds)

    @property
    def seed(self) -> int:
        return self.seeds[0]

    @property
    def state(self) -> dict[str, Any]:
        return self.states[0]

    @property
    def generator(self) -> torch.Generator:
        return self.generators[0]

    @property
    def last_losses(self) -> dict[str, float]:
        return self.member_losses[0]

    @property
    def policy(self) -> nn.Module:
        return self.member_policy(0)

    def member(self, k: int) -> Member:
        return Member(self, k)

    def member_module(self, name: str, k: int) -> nn.Module | None:
        stack = self._stacks().get(name)
        return None if stack is None else stack.member(k)

    def member_policy(self, k: int) -> nn.Module:
        """Seed k's policy as its checkpoint holds it: the weights' moving average where
        the run keeps one (``policy_average``), else the last step's."""
        return self.member_module("policy_average" if "policy_average" in self._stacks() else "policy", k)

    # -- hooks ---------------------------------------------------------------
    def _make_normalizer(self, dataset: Any) -> Normalizer:
        return Normalizer.from_dataset(dataset)

    def _stacks(self) -> dict[str, Stack]:
        return {}

    def _optimizers(self) -> dict[str, Adam]:
        return {}

    def _extra_tensors(self, k: int) -> dict[str, Tensor]:
        return {}

    def _load_extra_tensors(self, k: int, tensors: dict[str, Tensor]) -> None:
        pass

    # -- helpers -------------------------------------------------------------
    def _stack(self, build: Callable[[], nn.Module], salt: int) -> Stack:
        """Every seed's module, initialised from (seed, salt) independently of the
        global RNG, batched into one."""
        return Stack([seeded_init(s * 1000 + salt, build) for s in self.seeds]).to(self.device)

    def _adam(self, stack: Stack, lr: float, betas: Sequence[float] = (0.9, 0.999), weight_decay: float = 0.0) -> Adam:
        return Adam(stack.parameters(), self.size, lr, betas, weight_decay)

    @staticmethod
    def _average(stack: Stack) -> Stack:
        """A copy of ``stack`` that ``_update_average`` moves towards it (no gradients of its own)."""
        average = copy.deepcopy(stack)
        for p in average.parameters():
            p.requires_grad_(False)
        return average

    @staticmethod
    @torch.no_grad()
    def _update_average(average: Stack, stack: Stack, decay: float) -> None:
        """Polyak averaging, every member at once: average <- decay average + (1 - decay) weights."""
        for a, p in zip(average.parameters(), stack.parameters()):
            a.lerp_(p, 1.0 - decay)

    def _record_losses(self, losses: dict[str, Tensor], members: Sequence[int] | None = None) -> None:
        """Per-member losses (tensors [K], or [len(members)] for those members) as floats."""
        members = range(self.size) if members is None else members
        values = {name: v.detach().reshape(-1).double().cpu().tolist() for name, v in losses.items()}
        for i, k in enumerate(members):
            self.member_losses[k] = {name: vals[i] if len(vals) > 1 else vals[0] for name, vals in values.items()}

    def _progress(self, callback: Callable[[dict], None] | None, stage: str, pool_size: int = 0,
                  return_filter: float = float("nan"), total_steps: int = 0, t0: float | None = None,
                  losses: dict[str, Tensor] | None = None, **extra: Any) -> None:
        """A progress report (the first seed's step, stage and losses; with several
        seeds, ``seeds`` and ``member_losses`` beside them)."""
        if losses:
            self._record_losses(losses)
        if callback is None:
            return
        st = self.states[0]
        elapsed = st["elapsed_s"] + (time.perf_counter() - t0 if t0 is not None else 0.0)
        report = {"step": int(st["step"]), "total_steps": int(total_steps), "stage": stage, "pool_size": int(pool_size),
                  "return_filter": float(return_filter), "losses": dict(self.last_losses),
                  "elapsed_s": float(elapsed), **extra}
        if self.size > 1:
            report.update(seeds=list(self.seeds), member_losses=[dict(m) for m in self.member_losses])
        callback(report)

    def _add_elapsed(self, t0: float) -> None:
        dt = time.perf_counter() - t0
        for st in self.states:
            st["elapsed_s"] += dt

    def _result(self, per_member: list[dict[str, Any]]) -> dict[str, Any]:
        """What ``run`` returns: the seed's metrics, or the first seed's with every seed's under ``members``."""
        if self.size == 1:
            return per_member[0]
        return {**per_member[0], "seeds": list(self.seeds), "members": per_member}

    # -- state ---------------------------------------------------------------
    def member_state_dict(self, k: int) -> tuple[dict[str, Tensor], dict[str, Any]]:
        tensors: dict[str, Tensor] = {}
        stacks = self._stacks()
        for sname, stack in stacks.items():
            for key, v in stack.member_state(k).items():
                tensors[f"{sname}.{key}"] = v.to("cpu", copy=True)
        optim_meta = {}
        for oname, opt in self._optimizers().items():
            t, m = opt.member_state(k, stacks[oname].member_parameter_shapes(), f"optim.{oname}")
            tensors.update(t)
            optim_meta[oname] = m
        tensors["rng.torch"] = self.generators[k].get_state().to("cpu", copy=True)
        for key, v in self._extra_tensors(k).items():
            tensors[f"extra.{key}"] = v.detach().to("cpu", copy=True)
        meta = {
            "algorithm": self.name,
            "config": self.config.to_dict(),
            "seed": self.seeds[k],
            "device_type": self.device.type,
            "dataset_id": self.dataset_id,
            "policy": stacks["policy"].template.config(),
            "normalizer": self.normalizer.to_dict(),
            "action_scaler": self.scaler.to_dict(),
            "optimizers": optim_meta,
            "state": _jsonable(self.states[k]),
            "torch_version": torch.__version__,
        }
        return tensors, meta

    def load_member_state_dict(self, k: int, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        if meta.get("algorithm") != self.name:
            raise ValueError(f"{self.name}: the state is of algorithm {meta.get('algorithm')!r}")
        if meta.get("dataset_id", "") != self.dataset_id:
            raise ValueError(f"{self.name}: the state was trained on dataset {meta.get('dataset_id')!r}, "
                             f"this run has dataset {self.dataset_id!r}")
        mine, theirs = self.config.to_dict(), dict(meta.get("config", {}))
        # An option newer than the state (the image encoder's) was its default then.
        theirs = {**{k: v for k, v in self.Config().to_dict().items() if k not in theirs}, **theirs}
        diff = sorted(key for key in set(mine) | set(theirs) if key != "log_every" and mine.get(key) != theirs.get(key))
        if diff:
            raise ValueError(f"{self.name}: the state was made with another configuration "
                             f"({', '.join(f'{key}: {theirs.get(key)!r} vs {mine.get(key)!r}' for key in diff)})")
        seed = self.seeds[k]
        if int(meta.get("seed", seed)) != seed:
            raise ValueError(f"{self.name}: the state was made with seed {meta.get('seed')}, this run has {seed}")
        stacks = self._stacks()
        for sname, stack in stacks.items():
            prefix = f"{sname}."
            stack.load_member(k, {key[len(prefix):]: v for key, v in tensors.items() if key.startswith(prefix)})
        for oname, opt in self._optimizers().items():
            prefix = f"optim.{oname}"
            opt.load_member_state(k, prefix, tensors, _adam_meta(meta["optimizers"][oname], prefix, tensors))
        rng = tensors["rng.torch"]
        if meta.get("device_type") == self.device.type:
            self.generators[k].set_state(rng.to(torch.uint8).cpu())
        else:  # another device's RNG stream: continue validly, but not bit for bit
            self.generators[k].manual_seed(seed + int(meta["state"]["step"]) + 1)
        self._load_extra_tensors(k, {key[len("extra."):]: v.to(self.device) for key, v in tensors.items()
                                     if key.startswith("extra.")})
        self.states[k] = dict(meta["state"])

    def state_dict(self) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """The state of a single run (``member_state_dict(k)`` for each seed of a batched one)."""
        if self.size != 1:
            raise ValueError(f"{self.name}: a run of {self.size} seeds has one state per seed: member_state_dict(k)")
        return self.member_state_dict(0)

    def load_state_dict(self, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        if self.size != 1:
            raise ValueError(f"{self.name}: a run of {self.size} seeds loads one state per seed: load_state_dicts")
        self.load_member_state_dict(0, tensors, meta)

    def load_state_dicts(self, states: Sequence[tuple[dict[str, Tensor], dict[str, Any]]]) -> None:
        if len(states) != self.size:
            raise ValueError(f"{self.name}: {len(states)} states for {self.size} seeds")
        steps = {int(meta["state"]["step"]) for _, meta in states}
        if self.shared_schedule and len(steps) > 1:
            raise ValueError(f"{self.name}: the seeds' states are at different steps ({sorted(steps)}); "
                             f"resume them in separate runs")
        for k, (tensors, meta) in enumerate(states):
            self.load_member_state_dict(k, tensors, meta)

    # -- common ----------------------------------------------------------------
    def metrics(self, k: int = 0) -> dict[str, Any]:
        st = self.states[k]
        return {"algorithm": self.name, "seed": self.seeds[k], "steps": int(st["step"]),
                "elapsed_s": float(st["elapsed_s"]), "finished": bool(st["done"]), "losses": dict(self.member_losses[k])}


def nll(policy: nn.Module, obs_n: Tensor, act_unit: Tensor) -> Tensor:
    """The BC loss, -E[log pi(a|s)], per member ([K] for a stacked policy on [K, B, .])."""
    return -policy.log_prob(obs_n, act_unit).mean(-1)
