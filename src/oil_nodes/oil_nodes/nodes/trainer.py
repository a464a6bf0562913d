"""trainer: BC, COIL, DWBC and BCND from a dataset, as a job or as an action server.

    ros2 run oil_nodes trainer --ros-args -p dataset:=data/reacher_mixed.oilds -p algorithm:=dwbc \\
        -p output:=policies/dwbc.safetensors -p config.steps:=20000
    ros2 run oil_nodes trainer --ros-args --params-file config/trainer.yaml
    ros2 run oil_nodes trainer --ros-args -p serve:=true          # the ~/train action (oil_msgs/Train)
    ros2 run oil_nodes trainer --ros-args -p dataset:=data/reacher_mixed.oilds -p algorithm:=bc \
        -p output:=policies/bc.seed{seed}.safetensors -p seeds:="[0, 1, 2]"     # three seeds, one batched run

As a job it trains, saves and exits 0. Progress goes to ~/progress
(oil_msgs/TrainingProgress) and, in a terminal, to a progress bar. Ctrl-C or
SIGTERM stops at the next step and writes a resumable checkpoint
(``<output>.resume.safetensors``); run again with ``resume_from`` set to it to
continue. As a server, each goal runs in a worker thread (feedback, cancel
and progress keep flowing); a cancelled goal saves a resumable checkpoint.
Hyperparameters: parameters under ``config.`` (``-p config.steps:=20000``, or
a ``config:`` mapping in the parameter file), over those of ``config_file``
(a YAML file of them). ``seeds`` (a list; empty: ``seed``) trains several
seeds together as one batched model and writes one checkpoint per seed
(``{seed}`` in ``output`` and ``resume_from``, or ``<stem>.seed<k>``).
``holdout_episodes`` (a list of episode indices) keeps those episodes out of
training, for ``rank`` to score the policies on; the checkpoints name them.
The train action's goal has the same ``seeds`` and ``holdout_episodes``.
``checkpoint_every`` (steps; 0: off) also writes the resumable checkpoint
every that many steps, so a job killed outright loses at most that much:
``resume_from:=auto`` resumes from it if there is one (else starts afresh),
so rerunning a killed job's command with it continues the job, ending as an
undisturbed run would. ``cluster`` (default empty: RAY_ADDRESS's Ray cluster if
set, else here; ``local``; ``auto``; a Ray address) runs a job as one task on a
Ray cluster (with a GPU request for device cuda), progress and Ctrl-C passed
through (docs/clusters.md); paths are then the cluster's.
"""

from __future__ import annotations

import math
import sys
import threading
import traceback
from pathlib import Path

import rclpy
import yaml
from oil_msgs.action import Train
from oil_msgs.msg import TrainingProgress
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.duration import Duration
from rclpy.node import Node
from tqdm import tqdm

from oil_nodes.compute import ComputeError, connect, gpus_for
from oil_nodes.nodes.runner import run_node
from oil_nodes.train import TrainError, label_warnings, resumable_path, train, train_remotely


def progress_msg(p: dict, run_id: str, algorithm: str, stamp) -> TrainingProgress:
    msg = TrainingProgress(run_id=run_id, algorithm=algorithm, step=int(p["step"]), total_steps=int(p["total_steps"]),
                           stage=int(p.get("stage_index", 0)), pool_size=int(p.get("pool_size", 0)),
                           return_filter=float(p.get("return_filter", math.nan)),
                           loss_names=list(p["losses"]), loss_values=[float(v) for v in p["losses"].values()],
                           elapsed_s=float(p["elapsed_s"]))
    msg.header.stamp = stamp
    return msg


class ProgressBar:
    """tqdm in a terminal, nothing otherwise (logs and tests stay clean)."""

    def __init__(self, enabled: bool):
        self.bar = tqdm(total=0, unit="step", dynamic_ncols=True) if enabled else None

    def update(self, p: dict) -> None:
        if self.bar is None:
            return
        if p["total_steps"] and self.bar.total != p["total_steps"]:
            self.bar.total = p["total_steps"]
        self.bar.n = p["step"]
        pool = {"pool": p["pool_size"]} if p.get("pool_size") else {}
        self.bar.set_postfix({"stage": p.get("stage", ""), **pool, **{k: f"{v:.3f}" for k, v in p["losses"].items()}})

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def load_config(text: str, path: str) -> dict:
    config = {}
    try:
        if path:
            config.update(yaml.safe_load(Path(path).read_text()) or {})
        if text:
            config.update(yaml.safe_load(text) or {})
    except (OSError, yaml.YAMLError) as exc:
        raise TrainError(f"config: {exc}") from None
    if not isinstance(config, dict):
        raise TrainError(f"config: expected a mapping of hyperparameters, got {type(config).__name__}")
    return config


class Trainer(Node):
    def __init__(self):
        # config.* parameters are the algorithm's hyperparameters: any name, checked by the algorithm.
        super().__init__("trainer", allow_undeclared_parameters=True,
                         automatically_declare_parameters_from_overrides=True)
        declare = lambda name, value: None if self.has_parameter(name) else self.declare_parameter(name, value)  # noqa: E731
        declare("dataset", "")
        declare("algorithm", "coil")
        declare("config_file", "")  # a YAML file of hyperparameters
        declare("output", "policy.safetensors")
        declare("resume_from", "")  # a resumable checkpoint, or auto: output's, if a stopped or killed job left one
        declare("checkpoint_every", 0)  # steps between periodic resumable checkpoints (0: none)
        declare("seed", 0)
        for name in ("seeds", "holdout_episodes"):  # seeds trained together (empty: [seed]); episodes kept back
            if not self.has_parameter(name):
                self.declare_parameter(name, [], ParameterDescriptor(type=ParameterType.PARAMETER_INTEGER_ARRAY))
        declare("device", "cpu")  # cpu, cuda or auto
        declare("serve", False)  # action server instead of one job
        declare("wait_for_subscribers", False)  # a job first waits until ~/progress has a subscriber
        declare("cluster", "")  # a job runs here (local, or empty without RAY_ADDRESS) or as a task on Ray
        p = lambda name: self.get_parameter(name).value  # noqa: E731

        self.stop = threading.Event()
        self.finished = False
        self.exit_status = 0
        self.worker: threading.Thread | None = None
        self.progress_pub = self.create_publisher(TrainingProgress, "~/progress", 10)
        self.latest: dict | None = None
        if p("serve"):
            self.side_node = rclpy.create_node("trainer_action", context=self.context)
            ActionServer(self.side_node, Train, f"{self.get_fully_qualified_name()}/train", self.execute,
                         cancel_callback=lambda _: CancelResponse.ACCEPT, callback_group=ReentrantCallbackGroup())
            self.get_logger().info("serving the train action")
            return
        if not p("dataset"):
            raise TrainError("parameter dataset: the dataset to train on is required (or serve:=true)")
        job = dict(dataset_path=p("dataset"), algorithm=p("algorithm"), output=p("output"),
                   config={**load_config("", p("config_file")), **self.config_parameters()}, seed=int(p("seed")),
                   seeds=[int(s) for s in (p("seeds") or [])] or None, device=p("device"),
                   resume=p("resume_from") or None, holdout=[int(i) for i in (p("holdout_episodes") or [])],
                   checkpoint_every=int(p("checkpoint_every")))
        self.cluster = str(p("cluster"))
        self.wait_for_subscribers = bool(p("wait_for_subscribers"))
        self.worker = threading.Thread(target=self.run_job, args=(job,), daemon=True)
        self.worker.start()

    def config_parameters(self) -> dict:
        return {name[len("config."):]: param.value for name, param in self._parameters.items()
                if name.startswith("config.")}

    def on_progress(self, p: dict, run_id: str, algorithm: str, bar: ProgressBar | None = None) -> None:
        self.latest = p
        self.progress_pub.publish(progress_msg(p, run_id, algorithm, self.get_clock().now().to_msg()))
        if bar is not None:
            bar.update(p)

    def run_job(self, job: dict) -> None:
        log = self.get_logger()
        bar = ProgressBar(sys.stderr.isatty())
        run_id = Path(job["output"]).stem
        try:
            if self.wait_for_subscribers:
                log.info("waiting for a subscriber on ~/progress")
                while self.progress_pub.get_subscription_count() == 0 and not self.stop.wait(0.05):
                    pass
            seeds = job["seeds"] or [job["seed"]]
            log.info(f"training {job['algorithm']} on {job['dataset_path']} "
                     f"(seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}, {job['device']})")
            self.warn_about_labels(job["algorithm"], job["dataset_path"], job["config"])
            result = self.train(job, lambda p: self.on_progress(p, run_id, job["algorithm"], bar))
            bar.close()
            if result["finished"]:
                log.info(f"wrote {', '.join(result['checkpoints'])} ({result['metrics']['steps']} steps, "
                         f"{result['metrics']['elapsed_s']:.1f} s)")
            else:
                log.info(f"stopped: resumable checkpoint(s) {', '.join(result['checkpoints'])} "
                         f"(continue with -p resume_from:= set to them, {{seed}} for the seed)")
        except (TrainError, ValueError, ComputeError) as exc:
            bar.close()
            print(f"error: {exc}", file=sys.stderr)
            self.exit_status = 1
        except Exception:  # a bug: say so loudly, and fail
            bar.close()
            traceback.print_exc()
            self.exit_status = 1
        finally:
            # A job that ends at once must not take its last progress messages with it.
            self.progress_pub.wait_for_all_acked(Duration(seconds=2))
            self.finished = True

    def warn_about_labels(self, algorithm: str, dataset_path: str, config: dict) -> None:
        for warning in label_warnings(algorithm, dataset_path, config):
            self.get_logger().warning(warning)

    def train(self, job: dict, progress) -> dict:
        """The job here (in this thread), or with ``cluster`` naming Ray, as one task there (a GPU
        asked for with device cuda), its progress and Ctrl-C passed through a channel."""
        with connect(self.cluster, 1) as backend:
            if backend.name == "local":
                return train(**job, progress=progress, should_stop=self.stop.is_set)
            self.get_logger().info(f"training on the Ray cluster ({backend.describe()['nodes']} node(s))")
            channel = backend.channel()
            task = backend.submit(train_remotely, job, channel, gpus=gpus_for(job["device"]))
            stop_sent = False
            while not backend.ray.wait([task], timeout=0.2)[0]:
                for p in backend.ray.get(channel.drain.remote()):
                    progress(p)
                if self.stop.is_set() and not stop_sent:
                    channel.stop.remote()
                    stop_sent = True
            result = backend.result(task)
            for p in backend.ray.get(channel.drain.remote()):
                progress(p)
            return result

    def execute(self, goal_handle):
        goal = goal_handle.request
        outcome: dict = {}
        stop = threading.Event()

        def job():
            try:
                config = load_config(goal.config_yaml, "")
                self.warn_about_labels(goal.algorithm or "coil", goal.dataset_path, config)
                outcome["result"] = train(
                    goal.dataset_path, goal.algorithm or "coil", goal.output_path or "policy.safetensors", config,
                    resume=goal.resume_from or None, seeds=list(goal.seeds) or None,
                    holdout=list(goal.holdout_episodes),
                    progress=lambda p: self.on_progress(p, Path(goal.output_path or "policy").stem, goal.algorithm),
                    should_stop=lambda: stop.is_set() or self.stop.is_set())
            except (TrainError, ValueError) as exc:
                outcome["error"] = str(exc)

        worker = threading.Thread(target=job, daemon=True)
        worker.start()
        sent = None
        while worker.is_alive():
            worker.join(0.1)
            if goal_handle.is_cancel_requested:
                stop.set()
            if self.latest is not None and self.latest is not sent:
                sent = self.latest
                goal_handle.publish_feedback(Train.Feedback(progress=progress_msg(
                    sent, Path(goal.output_path or "policy").stem, goal.algorithm, self.get_clock().now().to_msg())))
        if "error" in outcome:
            goal_handle.abort()
            return Train.Result(success=False, message=outcome["error"])
        result = outcome["result"]
        metrics = {k: float(v) for k, v in result["metrics"].items() if isinstance(v, (int, float))}
        reply = Train.Result(success=result["finished"], checkpoint_path=result["checkpoint"],
                             checkpoint_paths=list(result["checkpoints"]),
                             metric_names=list(metrics), metric_values=list(metrics.values()),
                             message="finished" if result["finished"]
                             else f"stopped; resumable checkpoint {result['checkpoint']}")
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.succeed()
        return reply

    def shutdown(self) -> None:
        self.stop.set()  # a running job saves a resumable checkpoint
        if self.worker is not None:
            self.worker.join()


def main(args=None):
    return run_node(Trainer, args)


__all__ = ["Trainer", "main", "resumable_path"]

if __name__ == "__main__":
    main()
