"""What a model build did, with named fields: the typed view of a model's build statistics.

`build_model` records its statistics in `ShapeModel.stats`, a JSON object the model file keeps as
it is (older files may lack fields, a caller may add its own); `BuildReport.of(model)` reads
the fields shellpga writes, None (or the default) where a file predates one.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class BuildReport:
    """seconds: wall time in all; stage_seconds: per stage (decimation, mean, ...); functional,
    energy: the Fréchet functional and the mean energy at the end; arm_residual,
    mean_residual: the final Euler-Lagrange residuals (eqs. 23, 25); rounds: alternating rounds;
    tolerance: the Newton tolerance; coarse_vertices_target, decimation_reached, collapses: the
    groupwise decimation; fine_relaxation, modes_by: options the model was built with;
    approximate_reflections: which reflections at the mean are the variational approximation;
    peak_memory_mb: the process's high-water mark."""

    seconds: float | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)
    functional: float | None = None
    energy: float | None = None
    arm_residual: float | None = None
    mean_residual: float | None = None
    rounds: int | None = None
    tolerance: float | None = None
    coarse_vertices_target: int | None = None
    decimation_reached: bool | None = None
    collapses: int | None = None
    fine_relaxation: bool | None = None
    modes_by: str = "energy"
    approximate_reflections: dict = field(default_factory=dict)
    peak_memory_mb: float | None = None

    @classmethod
    def of(cls, model) -> BuildReport:
        """The report of `model`'s build statistics."""
        return cls.from_stats(model.stats)

    @classmethod
    def from_stats(cls, stats: dict) -> BuildReport:
        seconds = stats.get("seconds") if isinstance(stats.get("seconds"), dict) else {}
        decimation = stats.get("decimation") if isinstance(stats.get("decimation"), dict) else {}
        reflections = stats.get("approximate_reflections")
        return cls(
            seconds=seconds.get("total"),
            stage_seconds={k: v for k, v in seconds.items() if k != "total"},
            functional=stats.get("functional"),
            energy=stats.get("energy"),
            arm_residual=stats.get("arm_residual"),
            mean_residual=stats.get("mean_residual"),
            rounds=stats.get("rounds"),
            tolerance=stats.get("tolerance"),
            coarse_vertices_target=decimation.get("target"),
            decimation_reached=decimation.get("reached"),
            collapses=decimation.get("collapses"),
            fine_relaxation=stats.get("fine_relaxation"),
            modes_by=stats.get("modes_by", "energy"),
            approximate_reflections=reflections if isinstance(reflections, dict) else {},
            peak_memory_mb=stats.get("peak_memory_mb"),
        )
