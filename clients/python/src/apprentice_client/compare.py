"""Runs several specs (behaviour cloning against DAgger, say) on the same simulator and expert
with the same label budget, and returns their learning curves side by side: the comparison
the DAgger paper's figures make.

The server cuts every iteration exactly at its quota, so each run's iteration ``i`` aggregates
the same number of labels (a step quota of N: exactly N labeled steps, and D holds ``N * i``
after it; an episode quota of E: exactly E whole episodes). The runs differ only in what their
algorithm does with the labels::

    comparison = compare(
        client,
        {"bc": {**spec, "algorithm": "bc"}, "dagger": {**spec, "algorithm": "dagger"}},
        lambda: gym.make("CartPole-v1"),
        expert,
        quota={"steps": 500},
        iterations=5,
    )
    print(comparison.table())
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ._proto import types_pb2 as pb
from .client import Client
from .spec import run_spec
from .worker import Expert, Worker, WorkerStats

__all__ = ["compare", "Comparison", "Curve", "CurvePoint"]

#: Evaluation episodes a version gets when a spec does not say.
DEFAULT_EVALUATION_EPISODES = 5


@dataclass(frozen=True)
class CurvePoint:
    """A run after its iteration ``iteration``'s fit."""

    iteration: int
    #: Labeled steps the iteration aggregated, and the labels in D after it (what the fit
    #: trained on): the x axis of a curve.
    labeled_steps: int
    labels: int
    #: Whole episodes the iteration aggregated.
    episodes: int
    #: The mean return of the version the fit published (the learner alone, on the
    #: evaluation episodes), and the best of the run's versions so far; ``None`` unscored.
    mean_return: float | None
    best_return: float | None
    #: The 95 % interval (Student's t) of the version's validated score, the mean return
    #: unless the spec's validation names another metric, and of the best version's so far;
    #: ``None`` with fewer than two episodes.
    low: float | None = None
    high: float | None = None
    best_low: float | None = None
    best_high: float | None = None


@dataclass
class Curve:
    """One run's learning curve."""

    name: str
    run_id: str
    algorithm: str
    points: list[CurvePoint] = field(default_factory=list)
    #: What its worker did.
    stats: WorkerStats | None = None

    @property
    def final_best_return(self) -> float | None:
        return self.points[-1].best_return if self.points else None


@dataclass
class Comparison:
    """The runs' curves, in the order the specs were given."""

    curves: list[Curve]

    def rows(self) -> list[dict[str, Any]]:
        """One row per (run, iteration): ``name``, ``run_id``, ``algorithm``, ``iteration``,
        ``labeled_steps``, ``labels``, ``episodes``, ``mean_return``, ``best_return``, and
        the intervals ``low``, ``high``, ``best_low``, ``best_high``."""
        return [
            {
                "name": curve.name,
                "run_id": curve.run_id,
                "algorithm": curve.algorithm,
                "iteration": p.iteration,
                "labeled_steps": p.labeled_steps,
                "labels": p.labels,
                "episodes": p.episodes,
                "mean_return": p.mean_return,
                "best_return": p.best_return,
                "low": p.low,
                "high": p.high,
                "best_low": p.best_low,
                "best_high": p.best_high,
            }
            for curve in self.curves
            for p in curve.points
        ]

    def side_by_side(self) -> list[dict[str, Any]]:
        """One row per iteration: ``iteration``, then each run's ``{name}_labels``,
        ``{name}_best_return`` and that score's 95 % interval, ``{name}_best_low`` and
        ``{name}_best_high``."""
        depth = max((len(c.points) for c in self.curves), default=0)
        table = []
        for k in range(depth):
            row: dict[str, Any] = {"iteration": k + 1}
            for curve in self.curves:
                point = curve.points[k] if k < len(curve.points) else None
                row[f"{curve.name}_labels"] = None if point is None else point.labels
                row[f"{curve.name}_best_return"] = None if point is None else point.best_return
                row[f"{curve.name}_best_low"] = None if point is None else point.best_low
                row[f"{curve.name}_best_high"] = None if point is None else point.best_high
            table.append(row)
        return table

    def table(self) -> str:
        """:meth:`side_by_side` as aligned text."""
        rows = self.side_by_side()
        if not rows:
            return ""
        columns = list(rows[0])

        def cell(value: Any) -> str:
            if value is None:
                return "-"
            return f"{value:.1f}" if isinstance(value, float) else str(value)

        cells = [[cell(row[c]) for c in columns] for row in rows]
        widths = [max(len(c), *(len(r[k]) for r in cells)) for k, c in enumerate(columns)]
        lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True))]
        lines += ["  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)) for r in cells]
        return "\n".join(lines)


def _named(
    specs: Mapping[str, Mapping[str, Any] | pb.RunSpec] | Sequence[Mapping[str, Any] | pb.RunSpec],
) -> list[tuple[str, pb.RunSpec]]:
    if isinstance(specs, Mapping):
        return [(str(name), run_spec(spec)) for name, spec in specs.items()]
    named = []
    for k, spec in enumerate(specs):
        proto = run_spec(spec)
        named.append((proto.name or f"run{k + 1}", proto))
    return named


def _budget(proto: pb.RunSpec) -> tuple[int, int, int, int | None]:
    budget = proto.labeling.budget_per_iteration if proto.labeling.HasField("budget_per_iteration") else None
    return proto.quota.steps, proto.quota.episodes, proto.iterations, budget


def compare(
    client: Client,
    specs: Mapping[str, Mapping[str, Any] | pb.RunSpec] | Sequence[Mapping[str, Any] | pb.RunSpec],
    make_env: Callable[[], Any],
    expert: Expert | None,
    *,
    quota: Mapping[str, int] | None = None,
    iterations: int | None = None,
    seed: int | None = None,
    evaluation_episodes: int | None = None,
    worker_client: Client | None = None,
    **worker_options: Any,
) -> Comparison:
    """Creates a run of each spec and drives it to completion with a :class:`Worker` on a
    fresh ``make_env()`` and the same ``expert``, one run after the other, then reads each
    run's iterations back.

    Args:
        client: a client with the admin role (it creates the runs).
        specs: the runs to compare, by name (a mapping) or in order (named by their
            ``name``): spec dicts as :func:`~apprentice_client.run_spec` reads them, or
            ``RunSpec`` messages.
        make_env: a new environment for each run (the same simulator for all).
        expert: ``expert(observation) -> action``, as the :class:`Worker` calls it.
        quota, iterations, seed: set on every spec (``quota`` as ``{"steps": N}`` and/or
            ``{"episodes": E}``), so that every run has the same budget and the same episode
            seeds. Left out, the specs must already agree on their quota, label budget and
            iterations, or this raises ``ValueError``.
        evaluation_episodes: the episodes that score each version (with the learner alone,
            by the worker on ``make_env()``'s simulator, or by the server on a built-in
            environment); a spec that sets none gets this, else
            :data:`DEFAULT_EVALUATION_EPISODES`.
        worker_client: the client the workers stream with (a worker token); ``client`` by
            default.
        worker_options: passed to every :class:`Worker` (``batch_steps``, ``horizon``, ...).

    Returns:
        a :class:`Comparison`: each run's curve (labels in D and the best return so far,
        per iteration), :meth:`Comparison.rows` and :meth:`Comparison.side_by_side`.
    """
    named = _named(specs)
    if not named:
        raise ValueError("specs: give at least one spec to run")
    if len({name for name, _ in named}) != len(named):
        raise ValueError(f"specs: two runs share a name ({[name for name, _ in named]}); name them apart")
    for _, proto in named:
        if quota is not None:
            unknown = set(quota) - {"steps", "episodes"}
            if unknown:
                raise ValueError(f"quota: unknown field {sorted(unknown)[0]}; quota takes steps and episodes")
            proto.quota.CopyFrom(pb.Quota(steps=int(quota.get("steps", 0)), episodes=int(quota.get("episodes", 0))))
        if iterations is not None:
            proto.iterations = iterations
        if seed is not None:
            proto.seed = seed
        if not proto.HasField("evaluation_episodes"):
            proto.evaluation_episodes = (
                DEFAULT_EVALUATION_EPISODES if evaluation_episodes is None else evaluation_episodes
            )
    first_name, first = named[0]
    for name, proto in named[1:]:
        if _budget(proto) != _budget(first):
            raise ValueError(
                f"specs: {name!r} has another budget than {first_name!r} "
                f"(quota steps, quota episodes, iterations, label budget: {_budget(proto)} against "
                f"{_budget(first)}); pass quota= and iterations= to give every run the same"
            )
    streaming = worker_client or client
    curves = []
    for name, proto in named:
        run = client.create_run(proto)
        env = make_env()
        try:
            stats = Worker(streaming, run.id, env, expert, **worker_options).run()
        finally:
            close = getattr(env, "close", None)
            if callable(close):
                close()
        finished = client.get_run(run.id)
        algorithm = pb.Algorithm.Name(proto.algorithm).removeprefix("ALGORITHM_").lower()
        curve = Curve(name, run.id, algorithm, stats=stats)
        best: float | None = None
        best_interval: tuple[float | None, float | None] = (None, None)
        for summary in finished.iterations:
            scored = summary.HasField("evaluation") and summary.evaluation.episodes > 0
            mean = float(summary.evaluation.mean_return) if scored else None
            bounded = scored and summary.evaluation.HasField("interval")
            interval = summary.evaluation.interval
            low, high = (float(interval.low), float(interval.high)) if bounded else (None, None)
            if mean is not None and (best is None or mean > best):
                best, best_interval = mean, (low, high)
            curve.points.append(
                CurvePoint(
                    iteration=int(summary.iteration),
                    labeled_steps=int(summary.labeled_steps),
                    labels=int(summary.dataset_size),
                    episodes=int(summary.episodes),
                    mean_return=mean,
                    best_return=best,
                    low=low,
                    high=high,
                    best_low=best_interval[0],
                    best_high=best_interval[1],
                )
            )
        curves.append(curve)
    return Comparison(curves)
