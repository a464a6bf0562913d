"""rank: which candidate policy to try first, scored offline by a DWBC discriminator.

    ros2 run oil_nodes rank --ros-args -p dataset:=data/robot.oilds -p judge:=policies/dwbc.safetensors \\
        -p candidates:="['policies/bc.safetensors', 'policies/coil.safetensors']"

Each candidate is scored on expert episodes that neither it nor the judge
was trained on: ``holdout_episodes`` (default: those the judge's training
held out, trainer's ``holdout_episodes``; with none held out, every
expert-labelled episode, which the candidates have seen). The criteria: the
judge's discriminator (the DWBC seed's offline policy selection: its mean d,
and its logit before the clip), d on the candidate's own actions in every
dataset state, the expert data's log-likelihood, action MSE, and with
``fqe_steps`` > 0 fitted Q evaluation (minutes per candidate set: it fits one
Q network per candidate). A candidate trained on a held-out episode is
refused by name. The answer is one pick: the top candidate by d on its own
actions, or with FQE by the rank average of the two, with a confidence (the
share of 1000 bootstrap resamples of the dataset's episodes in which it stays
first) and the others that come first in some resamples; a low confidence
says to evaluate those in the simulator too. With ``evaluate_episodes``
> 0 each is also scored in closed loop: swapped into a running policy_server
(~/load) while a running sim_bridge evaluates it (~/evaluate), and the table
says how well each offline criterion predicted the closed-loop ranking
(Spearman, Kendall, regret of its top pick). An evaluation that fails (no
episode ended for ``evaluation_stall_s``: sim_bridge died) is tried once more,
as soon as a sim_bridge answers again (waiting up to ``bridge_wait_s``); failed
twice, that candidate is reported as failed, by name, with its offline scores,
and the others are evaluated as usual. As a job it prints the table,
writes ``output`` (JSON) and exits; with ``serve:=true`` it serves the
``~/rank`` action (oil_msgs/Rank) instead. ``cluster`` (default empty:
RAY_ADDRESS's Ray cluster if set, else here; ``local``; ``auto``; a Ray address)
scores the candidates offline on a Ray cluster, one scorer per worker
(docs/clusters.md); the closed loop stays with the running sim_bridge.
"""

from __future__ import annotations

import math
import sys
import threading
import traceback
from dataclasses import asdict

import rclpy
from oil_msgs.action import Rank
from oil_msgs.msg import PolicyScore
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.action import ActionServer
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from oil_nodes.atomic import write_json
from oil_nodes.checkpoint import CheckpointError
from oil_nodes.compute import ComputeError, connect
from oil_nodes.dataset import DatasetError
from oil_nodes.nodes.clients import SimClient
from oil_nodes.nodes.runner import run_node
from oil_nodes.ranking import (
    DEFAULT_CRITERION,
    EvaluationFailed,
    RankingError,
    criteria_of,
    criteria_table,
    pick,
    rank,
    rank_order,
    table,
)


class Ranker(Node):
    def __init__(self):
        super().__init__("rank")
        self.declare_parameter("dataset", "")
        self.declare_parameter("judge", "")  # a DWBC checkpoint
        self.declare_parameter("candidates", [""])
        self.declare_parameter("holdout_episodes", [], ParameterDescriptor(type=ParameterType.PARAMETER_INTEGER_ARRAY))
        self.declare_parameter("fqe_steps", 0)  # 0: no FQE
        self.declare_parameter("evaluate_episodes", 0)  # 0: offline only
        self.declare_parameter("first_seed", 0)
        self.declare_parameter("output", "ranking.json")
        self.declare_parameter("policy_server", "/policy_server")
        self.declare_parameter("sim_bridge", "/sim_bridge")
        self.declare_parameter("serve", False)
        self.declare_parameter("evaluation_stall_s", 120.0)  # no episode ended for this long: the evaluation failed
        self.declare_parameter("bridge_wait_s", 30.0)  # how long a retry waits for sim_bridge to answer again
        self.declare_parameter("cluster", "")  # offline scores: here (local, empty without RAY_ADDRESS) or on Ray
        p = lambda name: self.get_parameter(name).value  # noqa: E731
        self.finished, self.exit_status = False, 0
        self.policy_server = p("policy_server")
        self.stall_s, self.bridge_wait_s = float(p("evaluation_stall_s")), float(p("bridge_wait_s"))
        self.cluster = str(p("cluster"))
        self.sim = SimClient(self, None, p("sim_bridge"))  # called from the worker; this node's executor spins
        if p("serve"):
            self.side_node = rclpy.create_node("rank_action", context=self.context)
            ActionServer(self.side_node, Rank, f"{self.get_fully_qualified_name()}/rank", self.execute,
                         callback_group=ReentrantCallbackGroup())
            self.get_logger().info("serving the rank action")
            return
        job = dict(dataset=p("dataset"), judge=p("judge"), checkpoints=[c for c in p("candidates") if c],
                   episodes=int(p("evaluate_episodes")), first_seed=int(p("first_seed")),
                   holdout=[int(i) for i in p("holdout_episodes")] or None, fqe_steps=int(p("fqe_steps")))
        for name in ("dataset", "judge"):
            if not job[name]:
                raise ValueError(f"parameter {name}: required (or serve:=true)")
        if not job["checkpoints"]:
            raise ValueError("parameter candidates: give the candidate checkpoints, e.g. -p candidates:=\"['a.safetensors']\"")
        threading.Thread(target=self.run_job, args=(job, p("output")), daemon=True).start()

    def closed_loop(self, episodes: int, first_seed: int):
        if episodes <= 0:
            return None

        def score(candidate) -> float:  # load_policy and send_goal wait for their servers
            for attempt in (1, 2):
                try:
                    return self.sim.score_checkpoint(candidate.checkpoint, episodes, first_seed, self.policy_server,
                                                     stall_s=self.stall_s, server_timeout_s=self.bridge_wait_s)
                except (TimeoutError, RuntimeError) as exc:
                    if attempt == 2:
                        raise EvaluationFailed(f"candidate {candidate.name}: closed-loop evaluation failed "
                                               f"twice, last: {exc}") from None
                    self.get_logger().warning(f"candidate {candidate.name}: closed-loop evaluation failed ({exc}); "
                                              f"trying once more when {self.sim.name} answers")

        return score

    def run_job(self, job: dict, output: str) -> None:
        log = self.get_logger()
        try:
            def progress(i, c):
                closed = f", closed loop {c.closed_loop:.1f}" if not math.isnan(c.closed_loop) else ""
                if c.closed_loop_error:
                    closed = f", closed loop FAILED: {c.closed_loop_error}"
                log.info(f"[{i}/{len(job['checkpoints'])}] {c.name}: {DEFAULT_CRITERION} "
                         f"{c.offline[DEFAULT_CRITERION]:.4f}{closed}")

            with connect(self.cluster, 1) as backend:
                candidates, criteria, scored_on = rank(job["dataset"], job["judge"], job["checkpoints"],
                                                       self.closed_loop(job["episodes"], job["first_seed"]), progress,
                                                       job["holdout"], job["fqe_steps"],
                                                       backend=backend if backend.name != "local" else None)
            chosen = pick(candidates)
            print(table(candidates), flush=True)
            if criteria:
                print("\n" + criteria_table(criteria), flush=True)
            print("\n" + chosen.describe(), flush=True)
            record = {"dataset": job["dataset"], "judge": job["judge"], "holdout_episodes": scored_on,
                      "pick": asdict(chosen), "criteria": criteria,
                      "candidates": [{"name": c.name, "checkpoint": c.checkpoint, "closed_loop": c.closed_loop,
                                      **({"closed_loop_error": c.closed_loop_error} if c.closed_loop_error else {}),
                                      **c.offline} for c in candidates]}
            write_json(output, record)
            log.info(f"wrote {output}")
        except (RankingError, CheckpointError, DatasetError, RuntimeError, TimeoutError, ComputeError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            self.exit_status = 1
        except Exception:  # a bug: say so loudly, and fail
            traceback.print_exc()
            self.exit_status = 1
        finally:
            self.finished = True

    def execute(self, goal_handle):
        goal = goal_handle.request
        total = len(goal.candidate_checkpoints)

        def progress(i, c):
            goal_handle.publish_feedback(Rank.Feedback(
                candidates_done=i, candidates_total=total, last_candidate=c.checkpoint,
                last_offline_score=c.offline[DEFAULT_CRITERION], last_closed_loop_score=c.closed_loop))

        result = Rank.Result()
        try:
            candidates, criteria, _ = rank(goal.dataset, goal.judge_checkpoint, list(goal.candidate_checkpoints),
                                        self.closed_loop(int(goal.evaluate_episodes), int(goal.first_seed)), progress,
                                        list(goal.holdout_episodes) or None, int(goal.fqe_steps))
            chosen = pick(candidates)
        except (RankingError, CheckpointError, DatasetError, RuntimeError, TimeoutError) as exc:
            goal_handle.abort()
            result.success, result.message = False, str(exc)
            return result
        stamp = self.get_clock().now().to_msg()
        closed_ranks = rank_order([c.closed_loop for c in candidates]) if criteria else [0] * len(candidates)
        for criterion in criteria_of(candidates):
            for c, r, cr in zip(candidates, rank_order([c.offline[criterion] for c in candidates]), closed_ranks):
                score = PolicyScore(policy_id=c.name, checkpoint=c.checkpoint, criterion=criterion,
                                    offline_score=c.offline[criterion], offline_rank=r,
                                    closed_loop_score=c.closed_loop, closed_loop_rank=cr)
                score.header.stamp = stamp
                result.scores.append(score)
        if criteria:
            result.criteria = list(criteria)
            result.spearman = [v["spearman"] for v in criteria.values()]
            result.kendall = [v["kendall"] for v in criteria.values()]
            result.regret = [v["regret"] for v in criteria.values()]
        goal_handle.succeed()
        failed = [c.name for c in candidates if c.closed_loop_error]
        result.pick_checkpoint, result.pick_criterion = chosen.checkpoint, chosen.criterion
        result.pick_confidence = chosen.confidence
        result.success, result.message = True, f"ranked {len(candidates)} candidates; {chosen.describe()}" + (
            f"; closed-loop evaluation failed for {', '.join(failed)}" if failed else "")
        return result


def main(args=None):
    return run_node(Ranker, args)


if __name__ == "__main__":
    main()
