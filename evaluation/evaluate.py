"""Baseline evaluation: every scenario x shield x policy x seed, in parallel processes if asked.

``ccbf eval`` (:mod:`ccbf_app.evaluate`) is the command line of this module.

Each combination is one episode of :func:`ccbf_env.runner.run_episode` in the PettingZoo env,
measured by :func:`ccbf_env.metrics.episode_metrics`; :func:`evaluate` writes ``results.json``
(one row per episode, the aggregates and the run's metadata), ``results.md`` (the aggregated
tables) and the plots of :mod:`evaluation.report`.

Specifications
--------------
Scenarios, shields and policies are given as ``NAME[:KEY=VALUE[:KEY=VALUE...]]``, separated by
commas (values are read as int, float, ``true``/``false``, else text):

- scenario: a name of ``ccbf_env.SCENARIOS``; keys are scenario overrides (``N`` is short for
  ``n_agents``: ``random:N=5``) or env arguments (``max_cycles``, ``init_noise``, ...).
- shield: a mode of ``ccbf_env.modes.MODES`` (the bundled ``SHIELD_MODES`` and any registered);
  ``config=PRESET`` starts from a preset (``paper_literal``), ``tau=T`` sets the look-ahead
  (a scenario field, docs/math.md §8.5), any other key is a :class:`ccbf_env.ShieldConfig`
  field:
  ``collaborative:neighbor_accel_scaling=paper_inverse_tau`` is the paper's 1/tau.
  ``--shield-config PRESET`` adds ``config=PRESET`` to every shield spec but ``none`` that
  names no preset (``ccbf eval --suite full --shield-config input_aware``).
- policy: a name of ``policies.POLICIES`` with its keyword arguments (``consensus:shape=wedge``,
  ``sb3:path=model.zip``).

Seeds
-----
``--seeds K`` runs seeds 0 .. K-1. For the generated scenarios (``random``, ``dense_field``) the
seed picks the field (the generator's ``seed``) and the start is not jittered; for the others it
seeds the env's ``init_noise`` jitter of the start (:data:`DEFAULT_INIT_NOISE` m unless the spec
sets ``init_noise``). The reset seed, and with it the random policy, is the seed in both cases.
Every number of a row is a function of its specification and seed, except the timings
(:data:`TIMING_KEYS`): ``--workers`` and ``--backend`` change nothing else.

Backends
--------
``local`` (default) runs the episodes in this process, or in ``--workers`` spawned processes;
``ray`` runs each episode as a Ray task (:mod:`evaluation.ray_backend`, the ``ray`` extra) on a
local Ray instance or on the cluster at ``--ray-address``.

Batches
-------
The local backend runs jobs that differ only in the seed (the same env keywords and policy spec:
every seed of a non-generated scenario; a generated one's seed picks another field) as one
:class:`ccbf_env.batch.FormationBatch` of up to :data:`MAX_BATCH` formations, each with its own
policy instance (:func:`ccbf_env.runner.run_episodes`); with ``--workers`` > 1 the batches are
split until every worker has one. The rows are those of one episode per job except the timings:
a batched episode's ``ms_per_step`` and ``env_ms_per_step`` are its share of each batch step
(the step's time divided by the formations it stepped) and its ``wall_s`` the batch's wall time
divided by its episodes. ``batch=False`` (``ccbf eval --no-batch``) and the ``ray`` backend run
one env per episode (:func:`run_job`).
"""

from __future__ import annotations

import json
import multiprocessing
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ccbf_env.cbf.config import PRESETS, SHIELD_MODES, ShieldConfig
from ccbf_env.env import make_core
from ccbf_env.errors import ConfigError, ShieldWarning
from ccbf_env.formation_v0 import parallel_env
from ccbf_env.metrics import episode_metrics
from ccbf_env.modes import MODES, Mode, get_mode, register_mode
from ccbf_env.progress import Progress
from ccbf_env.provenance import run_metadata, scenario_parameters, shield_parameters
from ccbf_env.runner import EpisodeRecord, run_episode, run_episodes
from ccbf_env.scenarios import SCENARIOS
from ccbf_env.shield import resolve_config
from evaluation.report import aggregate, check_plotting, shield_summary, write_markdown, write_plots
from policies import POLICIES, make_policy

DEFAULT_INIT_NOISE = 0.05  # m, start jitter of the non-generated scenarios
GENERATED = ("random", "dense_field")  # scenarios whose seed picks the generated field
KEY_ALIASES = {"N": "n_agents"}
TIMING_KEYS = ("ms_per_step", "env_ms_per_step", "wall_s")
EVAL_OUT = "runs/eval"  # the default output folder
EVAL_BACKENDS = ("local", "ray")
MAX_BATCH = 64  # formations of one batch (jobs that differ only in the seed)


@dataclass(frozen=True)
class Spec:
    """``NAME[:KEY=VALUE...]`` parsed: ``label`` is the text as given (the row's key)."""

    name: str
    params: tuple[tuple[str, Any], ...]
    label: str


@dataclass(frozen=True)
class Job:
    """One episode to run (picklable: specs and a seed only)."""

    index: int
    scenario: Spec
    shield: Spec
    policy: Spec
    seed: int


def parse_value(text: str) -> Any:
    """``text`` as an int, a float, a bool (``true``/``false``), else the text itself."""
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            continue
    return text


def parse_spec(text: str) -> Spec:
    """Parse ``NAME[:KEY=VALUE...]``.

    Raises
    ------
    ConfigError
        If the name is empty or a part after ``:`` is not ``KEY=VALUE``.
    """
    label = text.strip()
    name, *parts = label.split(":")
    if not name:
        raise ConfigError(f"empty name in specification {text!r}")
    params = []
    for part in parts:
        key, sep, value = part.partition("=")
        if not sep or not key:
            raise ConfigError(f"{label!r}: expected KEY=VALUE after ':', got {part!r}")
        params.append((KEY_ALIASES.get(key, key), parse_value(value)))
    return Spec(name, tuple(params), label)


def parse_list(text: str, what: str) -> list[Spec]:
    """Comma-separated specifications; ``what`` names the option in errors."""
    specs = [parse_spec(part) for part in text.split(",") if part.strip()]
    if not specs:
        raise ConfigError(f"--{what}: no {what} given")
    return specs


def with_preset(shield: Spec, preset: str) -> Spec:
    """``shield`` started from ``preset`` (``config=PRESET`` appended to its label), unless it
    is ``none`` or names a preset already.

    Raises
    ------
    ConfigError
        If ``preset`` is not a preset name.
    """
    if preset not in PRESETS:
        raise ConfigError(f"--shield-config must be one of {sorted(PRESETS)}, got {preset!r}")
    if shield.name == "none" or any(key == "config" for key, _ in shield.params):
        return shield
    return Spec(shield.name, (*shield.params, ("config", preset)),
                f"{shield.label}:config={preset}")


def env_kwargs(scenario: Spec, shield: Spec, seed: int) -> dict[str, Any]:
    """Keywords of ``formation_v0.parallel_env`` for a scenario and shield spec and a seed.

    Raises
    ------
    ConfigError
        If the scenario or shield mode is unknown, or a shield option is invalid.
    """
    if scenario.name not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario.name!r}; choose from {sorted(SCENARIOS)}")
    get_mode(shield.name)
    overrides = dict(scenario.params)
    if scenario.name in GENERATED:
        overrides.setdefault("seed", seed)
    else:
        overrides.setdefault("init_noise", DEFAULT_INIT_NOISE)
    options = dict(shield.params)
    preset = options.pop("config", None)
    if "tau" in options:
        overrides["tau"] = options.pop("tau")
    config: ShieldConfig | None = None
    if preset is not None or options:
        config = resolve_config(preset).replace(**options)
    return {"scenario": scenario.name, "shield": shield.name, "shield_config": config,
            **overrides}


def run_job(job: Job) -> dict[str, Any]:
    """Run one episode; returns its row: the labels, the seed, ``n_agents``, the resolved
    ``shield_mode``, ``tau`` [s] and ``neighbor_accel_scaling``, :func:`episode_metrics` and the
    episode's ``wall_s``."""
    start = time.perf_counter()
    with warnings.catch_warnings():
        # The first uncertified step warns once per episode; the row counts every one of them.
        warnings.simplefilter("ignore", ShieldWarning)
        env = parallel_env(**env_kwargs(job.scenario, job.shield, job.seed))
        policy = make_policy(job.policy.name, env.scenario, **dict(job.policy.params))
        record = run_episode(env, policy, seed=job.seed)
    return _row(job, record, env.shield, time.perf_counter() - start)


def run_batch(jobs: Sequence[Job]) -> list[dict[str, Any]]:
    """Rows of jobs that differ only in the seed (:func:`batches`), run as one batch of
    ``len(jobs)`` formations; each row equals :func:`run_job`'s but for the timings (module
    docstring, Batches)."""
    start = time.perf_counter()
    first = jobs[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShieldWarning)  # as in run_job
        core = make_core(len(jobs), **env_kwargs(first.scenario, first.shield, first.seed))
        policies = [make_policy(first.policy.name, core.scenario, **dict(first.policy.params))
                    for _ in jobs]
        records = run_episodes(core, policies, [job.seed for job in jobs])
    wall = (time.perf_counter() - start) / len(jobs)
    return [_row(job, record, core.shield, wall)
            for job, record in zip(jobs, records, strict=True)]


def _row(job: Job, record: EpisodeRecord, shield: Any, wall_s: float) -> dict[str, Any]:
    """A job's row from its episode record and the shield that ran it."""
    return {"scenario": job.scenario.label, "shield": job.shield.label,
            "policy": job.policy.label, "seed": job.seed, "n_agents": record.scenario.n_agents,
            "shield_mode": shield.mode, "tau": record.scenario.tau,
            "neighbor_accel_scaling": shield.config.neighbor_accel_scaling,
            **episode_metrics(record), "wall_s": wall_s}


def batches(jobs: Sequence[Job], workers: int = 1,
            max_batch: int = MAX_BATCH) -> list[list[Job]]:
    """``jobs`` in batches of jobs that differ only in the seed (the same policy spec and the
    same :func:`env_kwargs`), at most ``max_batch`` each, in job order within a batch; with
    ``workers`` > 1 the largest batches are halved until there are ``workers`` of them (or
    every batch is one job), largest first, so that every worker has work."""
    groups: dict[tuple[Any, ...], list[Job]] = {}
    for job in jobs:
        kwargs = env_kwargs(job.scenario, job.shield, job.seed)
        key = (job.policy, tuple(sorted((name, repr(value)) for name, value in kwargs.items())))
        groups.setdefault(key, []).append(job)
    out = [group[i:i + max_batch] for group in groups.values()
           for i in range(0, len(group), max_batch)]
    while len(out) < workers:
        largest = max(range(len(out)), key=lambda i: len(out[i]))
        piece = out[largest]
        if len(piece) < 2:
            break
        half = (len(piece) + 1) // 2
        out[largest:largest + 1] = [piece[:half], piece[half:]]
    if workers > 1:
        out.sort(key=len, reverse=True)
    return out


def expand(blocks: Sequence[tuple[Sequence[Spec], Sequence[Spec], Sequence[Spec]]],
           seeds: int) -> list[Job]:
    """Jobs of every (scenarios, shields, policies) block's cross product, times the seeds."""
    if not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"--seeds must be an integer >= 1, got {seeds!r}")
    jobs: list[Job] = []
    for scenarios, shields, policies in blocks:
        for scenario in scenarios:
            for shield in shields:
                for policy in policies:
                    for seed in range(seeds):
                        jobs.append(Job(len(jobs), scenario, shield, policy, seed))
    return jobs


def validate(jobs: Sequence[Job]) -> None:
    """Build each distinct env and policy once (seed 0) so that a bad spec fails before the run.

    Raises
    ------
    ConfigError
        With the offending spec named.
    """
    seen: set[tuple[str, str, str]] = set()
    for job in jobs:
        key = (job.scenario.label, job.shield.label, job.policy.label)
        if key in seen:
            continue
        seen.add(key)
        if job.policy.name not in POLICIES:
            raise ConfigError(f"unknown policy {job.policy.name!r}; choose from "
                              f"{sorted(POLICIES)}")
        try:
            env = parallel_env(**env_kwargs(job.scenario, job.shield, job.seed))
            make_policy(job.policy.name, env.scenario, **dict(job.policy.params))
        except ConfigError as exc:
            raise ConfigError(f"{job.scenario.label} / {job.shield.label} / "
                              f"{job.policy.label}: {exc}") from exc


def parameters(jobs: Sequence[Job]) -> dict[str, dict[str, Any]]:
    """Every parameter of the runs: ``scenarios`` (scenario label -> all fields of its seed-0
    instance; other seeds pick another field or jitter the start) and ``shields`` (shield
    label -> mode, every :class:`ccbf_env.ShieldConfig` field and the look-ahead ``tau`` [s]
    it ran with)."""
    scenarios: dict[str, Any] = {}
    shields: dict[str, Any] = {}
    for job in jobs:
        if job.scenario.label not in scenarios:
            env = parallel_env(**{**env_kwargs(job.scenario, Spec("none", (), "none"), 0),
                                  "init_noise": 0.0})
            scenarios[job.scenario.label] = scenario_parameters(env.scenario)
        if job.shield.label not in shields:
            env = parallel_env(**env_kwargs(job.scenario, job.shield, 0))
            shields[job.shield.label] = {**shield_parameters(env.shield),
                                         "tau": env.scenario.tau}
    return {"scenarios": scenarios, "shields": shields}


def run_jobs(jobs: Sequence[Job], workers: int = 1, progress: bool = True,
             backend: str = "local", ray_address: str | None = None,
             batch: bool = True) -> list[dict[str, Any]]:
    """Rows of ``jobs`` in job order.

    ``backend="local"``: in this process, or in ``workers`` spawned processes, the jobs that
    differ only in the seed batched (:func:`batches`, :func:`run_batch`) unless ``batch`` is
    False (then one env per job, :func:`run_job`); ``backend="ray"``: one Ray task per job on
    the cluster at ``ray_address`` (None: Ray's default, :mod:`evaluation.ray_backend`), not
    batched; ``workers`` must then be 1.
    """
    _check_backend(backend, workers, ray_address)
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    pieces = (batches(jobs, workers) if batch and backend == "local"
              else [[job] for job in jobs])
    run = run_batch if batch else _run_one
    with Progress(len(jobs), "ccbf eval", "episode", progress) as bar:
        if backend == "ray":
            from evaluation.ray_backend import run_tasks

            rows = list(run_tasks(run_job, jobs, ray_address, on_result=bar.update))
        elif workers == 1:
            for piece in pieces:
                for job, row in zip(piece, run(piece), strict=True):
                    rows[job.index] = row
                bar.update(len(piece))
        else:
            context = multiprocessing.get_context("spawn")
            # Modes registered in this process are registered in each worker too.
            registered = [mode for name, mode in MODES.items() if name not in SHIELD_MODES]
            with ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                     initializer=_register_modes,
                                     initargs=(registered,)) as pool:
                futures = {pool.submit(run, piece): piece for piece in pieces}
                for future in as_completed(futures):
                    piece = futures[future]
                    for job, row in zip(piece, future.result(), strict=True):
                        rows[job.index] = row
                    bar.update(len(piece))
    return [row for row in rows if row is not None]


def _register_modes(modes: Sequence[Mode]) -> None:
    for mode in modes:
        if mode.name not in MODES:
            register_mode(mode)


def _run_one(jobs: Sequence[Job]) -> list[dict[str, Any]]:
    """:func:`run_job` of a one-job piece (the unbatched path of :func:`run_jobs`)."""
    return [run_job(job) for job in jobs]


def evaluate(jobs: Sequence[Job], out_dir: str | Path = EVAL_OUT, workers: int = 1,
             progress: bool = True, plots: bool = True,
             meta: dict[str, Any] | None = None, backend: str = "local",
             ray_address: str | None = None, batch: bool = True) -> dict[str, Any]:
    """Run ``jobs`` and write ``results.json``, ``results.md`` and (with ``plots``) the plots.

    Parameters
    ----------
    jobs : from :func:`expand`.
    out_dir : output folder, created if needed; files of the same names are replaced.
    workers : processes of the local backend (1: in this process).
    progress : show a progress bar (tqdm if installed) on stderr.
    plots : write the PNG plots (needs matplotlib, the ``render`` extra).
    meta : extra metadata for ``results.json`` and ``results.md`` (the command, the suite).
    backend : ``"local"`` or ``"ray"`` (:func:`run_jobs`).
    ray_address : the Ray cluster of the ``ray`` backend (None: Ray's default).
    batch : batch the jobs that differ only in the seed (local backend; :func:`run_jobs`).

    Returns
    -------
    The content of ``results.json``: ``meta`` (``meta``, :func:`ccbf_env.provenance.run_metadata`:
    versions, the git commit when known and the machine, and :func:`parameters`),
    ``episodes`` (one row per job, in job order),
    ``groups`` (:func:`evaluation.report.aggregate`) and ``shields``
    (:func:`evaluation.report.shield_summary`).

    Raises
    ------
    ConfigError
        If a spec is invalid (before anything runs).
    DependencyNotInstalled
        If ``plots`` and matplotlib is missing, or the ``ray`` backend and Ray (before anything
        runs).
    """
    _check_backend(backend, workers, ray_address)
    if backend == "ray":
        from evaluation.ray_backend import import_ray

        import_ray()
    if plots:
        check_plotting()
    validate(jobs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rows = run_jobs(jobs, workers, progress, backend, ray_address, batch)
    wall = time.perf_counter() - start
    groups = aggregate(rows)
    results = {
        "meta": {**(meta or {}), **run_metadata(), "episodes": len(rows),
                 "workers": workers, "backend": backend,
                 "batched": batch and backend == "local", "wall_s": wall,
                 "default_init_noise_m": DEFAULT_INIT_NOISE, "parameters": parameters(jobs)},
        "episodes": rows, "groups": groups, "shields": shield_summary(rows),
    }
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    write_markdown(results, out / "results.md")
    if plots:
        write_plots(rows, out)
    return results


def _check_backend(backend: str, workers: int, ray_address: str | None) -> None:
    if backend not in EVAL_BACKENDS:
        raise ConfigError(f"--backend must be one of {list(EVAL_BACKENDS)}, got {backend!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers must be an integer >= 1, got {workers!r}")
    if backend == "ray" and workers != 1:
        raise ConfigError("--workers is for the local backend; with --backend ray every CPU of "
                          "the Ray cluster runs episodes")
    if backend == "local" and ray_address is not None:
        raise ConfigError("--ray-address needs --backend ray")

