"""Validation on a simulator of the user's own: the Python worker runs each new version's
evaluation episodes (beta = 0) in a real gymnasium environment, reports them, and the server's
best version follows the reports, also when it is not the newest, and by a named metric to
minimise."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from apprentice_client import ApprenticeError, Client, EvaluationRecord, Worker
from apprentice_client import types as pb
from apprentice_client.worker import evaluation_seed
from conftest import cartpole_expert


def _spec(name: str, **extra: Any) -> dict[str, Any]:
    return {
        "name": name,
        "observation_dim": 4,
        "action_space": {"discrete": {"n": 2}},
        "algorithm": "dagger",
        "learner": {"kind": "logistic"},
        "quota": {"steps": 400},
        "iterations": 4,
        "seed": 3,
        "evaluation_episodes": 3,
        **extra,
    }


def _evaluations(run: pb.Run) -> dict[int, pb.Evaluation]:
    return {s.policy_version: s.evaluation for s in run.iterations if s.HasField("evaluation")}


def test_reported_validation_returns_an_older_version_when_later_ones_are_worse(
    admin: Client, worker_client: Client
) -> None:
    run = admin.create_run(_spec("python-reported-validation"))
    env = gym.make("CartPole-v1", max_episode_steps=200)
    worker = Worker(worker_client, run.id, env, None)

    def expert(observation: np.ndarray) -> int:
        # A good expert for iteration 1, then a saboteur: the data of iterations 2 to 4 teach
        # the opposite of balancing, so the versions fit on them drive worse than version 2.
        good = cartpole_expert(observation)
        return good if worker.stats.versions[-1] == 1 else 1 - good

    worker.expert = expert
    stats = worker.run()
    assert stats.completed
    assert sorted(stats.reports) == [2, 3, 4, 5], "every fitted version, the last one included"
    assert [r.seed for r in stats.evaluations[:3]] == [evaluation_seed(3, k) for k in range(3)]
    # Each version's own three episodes come first; a race for the best version asks for more
    # of the versions within noise of the leader, on the next evaluation seeds, the same for
    # each of them.
    firsts = [r.version for r in stats.evaluations if r.seed == evaluation_seed(3, 0)]
    assert firsts == [2, 3, 4, 5]
    seeds = {v: [r.seed for r in stats.evaluations if r.version == v] for v in (2, 3, 4, 5)}
    for version, ran in seeds.items():
        assert ran == [evaluation_seed(3, k) for k in range(len(ran))], version

    finished = admin.get_run(run.id)
    evaluations = _evaluations(finished)
    assert sorted(evaluations) == [2, 3, 4, 5]
    for version, e in evaluations.items():
        assert e.source == pb.EVALUATION_SOURCE_WORKERS
        mine = [r.total_return for r in stats.evaluations if r.version == version]
        assert e.episodes == len(mine) >= 3
        assert e.mean_return == pytest.approx(np.mean(mine))
        # The score's 95 % interval: Student's t on the episodes' sample deviation.
        assert e.interval.episodes == len(mine)
        assert e.interval.std == pytest.approx(np.std(mine, ddof=1))
        assert e.interval.low <= e.mean_return <= e.interval.high
    returns = {v: e.mean_return for v, e in evaluations.items()}
    # Behaviour cloning on the good labels balances a while; the saboteur's versions fall soon.
    assert returns[2] >= 100, returns
    assert max(returns[v] for v in (3, 4, 5)) < returns[2] / 2, returns
    assert finished.best_version == 2, returns
    assert finished.best_version != finished.policy_version


def test_the_best_version_may_minimise_a_metric_read_from_the_environment(admin: Client, worker_client: Client) -> None:
    spec = _spec(
        "python-validation-metric",
        validation={"source": "workers", "metric": "mean_abs_angle", "goal": "minimize"},
    )
    run = admin.create_run(spec)
    assert run.spec.validation.goal == pb.VALIDATION_GOAL_MINIMIZE
    env = gym.make("CartPole-v1", max_episode_steps=200)
    angles: list[float] = []

    def angle(wrapped: Any, record: EvaluationRecord) -> dict[str, float]:
        # A privileged measure: the pole's angle as the simulator holds it, not as observed.
        angles.append(abs(float(wrapped.unwrapped.state[2])))
        mean = float(np.mean([abs(i["angle"]) for i in record.infos]))
        return {"mean_abs_angle": mean, "fell": float(record.terminated)}

    class Angle(gym.Wrapper[np.ndarray, int, np.ndarray, int]):
        def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, float(reward), terminated, truncated, {**info, "angle": float(obs[2])}

    seeds = [11, 12, 13]
    stats = Worker(
        worker_client,
        run.id,
        Angle(env),
        cartpole_expert,
        evaluation_seeds=seeds,
        evaluation_metrics=angle,
    ).run()
    assert stats.completed
    # Its own episodes on its seeds; a race's on the seeds the server names (the run's).
    own = [r for r in stats.evaluations if r.seed in seeds]
    assert [r.seed for r in own] == seeds * 4
    raced = {r.seed for r in stats.evaluations} - set(seeds)
    assert raced <= {evaluation_seed(3, k) for k in range(24)}
    assert len(angles) == len(stats.evaluations) >= 12

    finished = admin.get_run(run.id)
    scores = {v: e.metrics["mean_abs_angle"] for v, e in _evaluations(finished).items()}
    assert sorted(scores) == [2, 3, 4, 5]
    for e in _evaluations(finished).values():
        assert e.score == pytest.approx(e.metrics["mean_abs_angle"])
        assert "fell" in e.metrics
    lowest = min(scores.values())
    leader = min(v for v, s in scores.items() if s == lowest)
    # The lowest mean wins outright, or a newer version within its noise does (the race's
    # tie-break at its budget).
    assert finished.best_version >= leader, scores


def test_a_run_that_counts_no_evaluation_episodes_takes_no_reports(admin: Client, worker_client: Client) -> None:
    run = admin.create_run(_spec("python-reported-none", evaluation_episodes=0))
    env = gym.make("CartPole-v1", max_episode_steps=50)
    with pytest.raises(ValueError, match="counts no evaluation episodes"):
        Worker(worker_client, run.id, env, cartpole_expert, evaluation_episodes=2).run(max_episodes=1)
    session = worker_client.open_session(run.id)
    with pytest.raises(ApprenticeError) as refused:
        worker_client.report_evaluation(session.session_id, 2, [{"seed": 1, "total_return": 1.0, "steps": 1}])
    assert "evaluation" in str(refused.value)


def test_a_validation_dict_becomes_the_message_and_a_wrong_choice_names_its_key() -> None:
    from apprentice_client import run_spec

    spec = run_spec(_spec("v", validation={"source": "workers", "metric": "crashes", "goal": "minimize"}))
    assert spec.validation == pb.Validation(
        source=pb.VALIDATION_SOURCE_WORKERS, metric="crashes", goal=pb.VALIDATION_GOAL_MINIMIZE
    )
    assert run_spec(_spec("v", validation={})).validation.source == pb.VALIDATION_SOURCE_UNSPECIFIED
    with pytest.raises(ValueError, match=r"validation\.goal"):
        run_spec(_spec("v", validation={"goal": "lowest"}))
    with pytest.raises(ValueError, match=r"validation\.direction: unknown key"):
        run_spec(_spec("v", validation={"metric": "x", "direction": "up"}))
    with pytest.raises(ValueError, match=r"spec\.evaluation_episode: unknown key; did you mean evaluation_episodes\?"):
        run_spec({**_spec("v"), "evaluation_episode": 5})
