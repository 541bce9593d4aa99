"""Sweeps: a grid of ``-S key=v1,v2`` overrides times seeds, each point a workflow run of its own, grouped
under one MLflow sweep run and summarised as mean ± std over seeds; run serially here or as Ray tasks."""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mlflow
import numpy as np

from lever_flow import owners, source, tracking
from lever_flow.tracking import ERROR_TAG, SEED_TAG, SWEEP_RUN_TAG, SWEEP_TAG, VARIANT_KEY_TAG, VARIANT_TAG
from lever_flow.workflow import artefacts
from lever_flow.workflow.engine import content_hash, run_workflow, stage_results
from lever_flow.workflow.errors import WorkflowError, error_line
from lever_flow.workflow.kinds import KINDS
from lever_flow.workflow.loader import LoadedWorkflow, load_workflow

EXECUTORS = ("local", "ray")
FINISHED, FAILED, KILLED = tracking.FINISHED, tracking.FAILED, tracking.KILLED
NO_GRID = "(base)"  # the label of the only grid point of a sweep over seeds alone


@dataclass(frozen=True)
class Variant:
    """One run of a sweep: a grid point's overrides and a seed."""

    overrides: tuple[str, ...]  # STAGE.key.path=value, as `lever-flow run -S` takes them
    label: str  # the overrides that differ between grid points
    seed: int


@dataclass
class Outcome:
    variant: Variant
    status: str  # FINISHED, FAILED or KILLED
    run_id: str | None = None  # the workflow run (None: it failed before one started)
    error: str | None = None
    reused: bool = False  # a finished run of an earlier sweep with the same resolved workflow and code
    seconds: float = 0.0  # inside run_workflow, where it ran
    cpu_seconds: float = 0.0  # CPU time of that process meanwhile (its subprocesses not counted)


@dataclass
class SummaryRow:
    variant: str
    stage: str
    metric: str
    values: list[float] = field(default_factory=list)  # one per finished seed

    @property
    def mean(self) -> float:
        return float(np.mean(self.values))

    @property
    def std(self) -> float | None:
        """Sample standard deviation over seeds (None with a single seed)."""
        return float(np.std(self.values, ddof=1)) if len(self.values) > 1 else None


@dataclass
class SweepResult:
    run_id: str  # the sweep run
    outcomes: list[Outcome]
    summary: list[SummaryRow]

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status != FINISHED]


# --- the grid -------------------------------------------------------------------------------------------


def split_values(raw: str) -> list[str]:
    """``v1,v2`` -> [v1, v2]; commas inside [...], {...} or quotes belong to the value (YAML flow style)."""
    parts, current, depth, quote = [], [], 0, None
    for char in raw:
        if quote:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append("".join(current).strip())
            current = []
            continue
        current.append(char)
    parts.append("".join(current).strip())
    return parts


def parse_grid(sets: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``-S key=v1,v2`` options as (key, values); a key with one value is set in every variant."""
    grid: list[tuple[str, list[str]]] = []
    for item in sets:
        if "=" not in item:
            raise WorkflowError(f"-S {item!r}: expected STAGE.key.path=value or STAGE.key.path=v1,v2,...")
        key, raw = (part.strip() for part in item.split("=", 1))
        values = split_values(raw)
        if len(values) > 1 and "" in values:
            raise WorkflowError(f"-S {item!r}: an empty value in the list")
        if len(set(values)) < len(values):
            raise WorkflowError(f"-S {item!r}: a value is listed twice")
        if key in (k for k, _ in grid):
            raise WorkflowError(f"-S {key!r} is given twice; list its values in one -S {key}=v1,v2")
        grid.append((key, values))
    return grid


def expand(grid: list[tuple[str, list[str]]], seeds: int) -> list[Variant]:
    """Every grid point times seeds 0..seeds-1, grid points in the order of the -S options."""
    varied = {key for key, values in grid if len(values) > 1}
    points = itertools.product(*[[f"{key}={value}" for value in values] for key, values in grid])
    variants = []
    for point in points:
        label = " ".join(o for o in point if o.split("=", 1)[0] in varied) or NO_GRID
        variants.extend(Variant(tuple(point), label, seed) for seed in range(seeds))
    return variants


def sweep_overrides(base: LoadedWorkflow, seed: int, threads: int | None) -> dict[str, str]:
    """What the sweep itself sets in each run: each stage's ``seed_keys`` (``kinds.KINDS``: the seed of a
    train stage's agent, of a demonstrate stage's episodes, of an explain stage's second estimator) and,
    with ``threads``, its ``threads_key``."""
    out = {}
    for name, stage in base.workflow.stages.items():
        kind = KINDS[stage.kind]
        out.update({f"{name}.{key}": str(seed) for key in kind.seed_keys})
        if threads is not None and kind.threads_key:
            out[f"{name}.{kind.threads_key}"] = str(threads)
    return out


def load_variants(file: str | Path, variants: list[Variant], threads: int | None) -> list[LoadedWorkflow]:
    """Every run's resolved workflow, validated before any run starts (bad input fails the whole sweep)."""
    base = load_workflow(file)
    owned = sweep_overrides(base, 0, threads)
    for override in variants[0].overrides:  # every variant sets the same keys
        key = override.split("=", 1)[0]
        if key in owned:
            raise WorkflowError(f"-S {key}: the sweep sets it (--seeds, --cpus-per-run)")
    loaded = []
    for variant in variants:
        own = sweep_overrides(base, variant.seed, threads)
        loaded.append(load_workflow(file, [*variant.overrides, *(f"{k}={v}" for k, v in own.items())]))
    return loaded


def variant_key(loaded: LoadedWorkflow, code: str) -> str:
    """What a run of a sweep depends on: its resolved workflow and the code."""
    return content_hash({"workflow": loaded.document, "code": code})


# --- running ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """A run to do: what it runs and the tags its workflow run gets."""

    variant: Variant
    loaded: LoadedWorkflow
    tags: dict[str, str]


def run_job(job: Job, tracking_uri: str, threads: int | None, echo: Callable[[str], None]) -> Outcome:
    """One workflow run of the sweep, here; a failure is its outcome, not an exception (Ctrl-C is)."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)  # what the stages do outside the agent's own thread setting
    start, cpu = time.perf_counter(), time.process_time()
    try:
        run_id = run_workflow(job.loaded, tracking_uri=tracking_uri, tags=job.tags, echo=echo)
        outcome = Outcome(job.variant, FINISHED, run_id)
    except Exception as error:
        failed = mlflow.search_runs(
            search_all_experiments=True,
            filter_string=" and ".join(
                f"tags.`{k}` = '{job.tags[k]}'" for k in (SWEEP_RUN_TAG, VARIANT_KEY_TAG)
            ),
            output_format="list",
        )
        outcome = Outcome(job.variant, FAILED, failed[0].info.run_id if failed else None, error_line(error))
    outcome.seconds, outcome.cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    return outcome


def _ray_job(cwd: str, job: Job, tracking_uri: str, threads: int) -> Outcome:
    """A Ray task: the job in the driver's working directory where this node has it."""
    if os.path.isdir(cwd):
        os.chdir(cwd)
    return run_job(job, tracking_uri, threads, echo=lambda line: None)


def run_local(jobs: list[Job], tracking_uri: str, threads: int | None, echo: Callable[[str], None]):
    """Serially, in this process: a run reuses the stages an earlier one finished (the engine's cache)."""
    for i, job in enumerate(jobs, 1):
        echo(f"[{i}/{len(jobs)}] {_name(job.variant)}: running")
        yield run_job(job, tracking_uri, threads, echo=lambda line: echo(f"    {line}"))


@contextlib.contextmanager
def ray_session(address: str | None) -> Iterator[None]:
    """Connect to the Ray cluster at ``address``, or start a local Ray with all this machine's CPUs, and
    shut it down after (a Ray already initialised in this process is used as it is)."""
    import ray

    if ray.is_initialized():
        yield
        return
    if address is not None:
        _check_reachable(address)
    try:
        ray.init(
            address=address,
            num_cpus=os.cpu_count() if address is None else None,
            include_dashboard=False,
            log_to_driver=False,  # the tasks' stage lines stay in Ray's logs; results are reported here
            logging_level="WARNING",
        )
    except Exception as error:  # an unreachable or incompatible cluster
        raise WorkflowError(f"Ray at {address or 'a local start'}: {error_line(error)}") from None
    try:
        yield
    finally:
        ray.shutdown()


def _check_reachable(address: str) -> None:
    """Refuse a HOST:PORT with no one listening at once (Ray itself would retry for minutes)."""
    host, _, port = address.rpartition(":")
    if "://" in address or not port.isdigit():
        return  # ray://..., auto: Ray's own checks
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as error:
        raise WorkflowError(f"--ray-address {address}: no Ray there ({error.strerror or error})") from None


def run_ray(jobs: list[Job], tracking_uri: str, threads: int, echo: Callable[[str], None]):
    """Each job a Ray task with ``threads`` CPUs (inside ``ray_session``). Ctrl-C cancels the tasks (the
    caller then ends the runs they left)."""
    import ray

    task = ray.remote(num_cpus=threads, max_retries=0)(_ray_job)
    refs = {}
    try:
        for job in jobs:
            refs[task.remote(os.getcwd(), job, tracking_uri, threads)] = job
        cpus = ray.cluster_resources().get("CPU", 0)
        echo(f"{len(jobs)} runs submitted to Ray ({cpus:g} CPUs, {threads} a run)")
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            job = refs[ready[0]]
            try:
                yield ray.get(ready[0])
            except ray.exceptions.RayError as error:  # the worker died: the run may be left RUNNING
                yield Outcome(job.variant, FAILED, error=error_line(error))
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref, force=True)
        ray.wait(list(refs), num_returns=len(refs), timeout=10)  # until the cancelled workers are gone
        raise


def _name(variant: Variant) -> str:
    return f"{variant.label} seed {variant.seed}"


def _finished_run(experiment_id: str, key: str) -> str | None:
    runs = mlflow.search_runs(
        [experiment_id],
        filter_string=f"tags.`{VARIANT_KEY_TAG}` = '{key}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
        output_format="list",
    )
    return runs[0].info.run_id if runs else None


def _end_running(sweep_run_id: str, status: str, error: str) -> None:
    """Mark every run of the sweep still RUNNING (workflow runs and their stage runs) ``status``."""
    client = mlflow.MlflowClient()
    workflow_runs = mlflow.search_runs(
        search_all_experiments=True,
        filter_string=f"tags.`{SWEEP_RUN_TAG}` = '{sweep_run_id}' and attributes.status = 'RUNNING'",
        output_format="list",
    )
    for run in workflow_runs:
        stages = mlflow.search_runs(
            [run.info.experiment_id],
            filter_string=(
                f"tags.`mlflow.parentRunId` = '{run.info.run_id}' and attributes.status = 'RUNNING'"
            ),
            output_format="list",
        )
        for stage in stages:
            client.set_terminated(stage.info.run_id, status)
        client.set_tag(run.info.run_id, ERROR_TAG, error)
        client.set_terminated(run.info.run_id, status)


def absolute_uri(uri: str) -> str:
    """A relative sqlite store as an absolute path, so that workers elsewhere open the same file."""
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        return prefix + str(Path(uri.removeprefix(prefix)).resolve())
    return uri


def run_sweep(
    file: str | Path,
    sets: Sequence[str] = (),
    *,
    seeds: int = 1,
    executor: str = "local",
    ray_address: str | None = None,
    cpus_per_run: int | None = None,
    tracking_uri: str | None = None,
    echo: Callable[[str], None] = print,
) -> SweepResult:
    """Run the sweep; failed runs are in the result (and the sweep run FAILED), not raised."""
    if executor not in EXECUTORS:
        raise WorkflowError(f"executor {executor!r}: expected one of {', '.join(EXECUTORS)}")
    threads = cpus_per_run if cpus_per_run is not None or executor == "local" else 1
    grid = parse_grid(sets)
    variants = expand(grid, seeds)
    loaded = load_variants(file, variants, threads)
    with ray_session(ray_address) if executor == "ray" else contextlib.nullcontext():
        return _sweep(file, grid, seeds, variants, loaded, executor, threads, tracking_uri, echo)


def _sweep(
    file: str | Path,
    grid: list[tuple[str, list[str]]],
    seeds: int,
    variants: list[Variant],
    loaded: list[LoadedWorkflow],
    executor: str,
    threads: int | None,
    tracking_uri: str | None,
    echo: Callable[[str], None],
) -> SweepResult:
    uri = absolute_uri(tracking.configure(tracking_uri))
    tracking.configure(uri)
    name = loaded[0].workflow.name
    # created here, before any worker opens the store
    experiment_id = tracking.experiment_id(name, loaded[0].workflow.description)
    commit, code = tracking.code_version(), source.source_hash()
    client = mlflow.MlflowClient()
    description = f"{seeds} seeds" + "".join(f"; {key}={','.join(values)}" for key, values in grid)
    sweep = client.create_run(
        experiment_id,
        run_name=f"{name} sweep",
        tags={
            SWEEP_TAG: description,
            tracking.tag("file"): str(file),
            "mlflow.source.git.commit": commit,
            tracking.SOURCE_HASH_TAG: code,
            "mlflow.source.name": "lever-flow sweep",
            **owners.owner_tags(),
        },
    )
    sweep_id = sweep.info.run_id
    echo(f"sweep run {sweep_id}: {len(variants)} runs ({description})")
    result: SweepResult | None = None

    def end(status: str, error: str | None) -> None:
        """The sweep's runs still RUNNING, then the sweep run itself, FAILED too when one of its runs did."""
        if status == FINISHED:  # what is RUNNING still had a Ray worker that died under it
            _end_running(sweep_id, FAILED, "its worker stopped")
            status = FAILED if result.failed else FINISHED
        else:
            _end_running(sweep_id, status, error)
            client.set_tag(sweep_id, ERROR_TAG, error)
        client.set_terminated(sweep_id, status)

    with tracking.ending_runs(error_line, end):
        for key, value in {"seeds": seeds, "executor": executor, "cpus_per_run": threads}.items():
            client.log_param(sweep_id, key, value)
        outcomes: dict[Variant, Outcome] = {}
        jobs = []
        for variant, workflow in zip(variants, loaded):
            key = variant_key(workflow, code)
            earlier = _finished_run(experiment_id, key)
            if earlier is not None:
                outcomes[variant] = Outcome(variant, FINISHED, earlier, reused=True)
                echo(f"{_name(variant)}: finished in an earlier sweep (run {earlier})")
                continue
            tags = {
                SWEEP_RUN_TAG: sweep_id,
                "mlflow.parentRunId": sweep_id,
                VARIANT_TAG: variant.label,
                SEED_TAG: str(variant.seed),
                VARIANT_KEY_TAG: key,
            }
            jobs.append(Job(variant, workflow, tags))
        if executor == "local":
            done = run_local(jobs, uri, threads, echo)
        else:
            done = run_ray(jobs, uri, threads, echo)
        for outcome in done:
            outcomes[outcome.variant] = outcome
            echo(f"{_name(outcome.variant)}: {_said(outcome)}")
        ordered = [outcomes[v] for v in variants]
        result = SweepResult(sweep_id, ordered, summarise(ordered))
        _log_summary(client, result, grid, seeds)
    return result


def _said(outcome: Outcome) -> str:
    if outcome.status == FINISHED:
        return f"finished (run {outcome.run_id}, {outcome.seconds:.0f} s)"
    return f"{outcome.status} (run {outcome.run_id}): {outcome.error}"


# --- the summary -----------------------------------------------------------------------------------------


def summarise(outcomes: list[Outcome]) -> list[SummaryRow]:
    """The headline metrics of every stage per grid point, over the seeds that finished."""
    rows: dict[tuple[str, str, str], SummaryRow] = {}
    for outcome in outcomes:
        if outcome.status != FINISHED:
            continue
        latest = {}  # a stage rerun inside the workflow run: its latest finished run counts
        for run, metrics in stage_results(outcome.run_id):
            if run.info.status == FINISHED:
                latest[run.data.tags.get(tracking.tag("stage"), run.info.run_name)] = metrics
        for stage, metrics in latest.items():
            for metric in tracking.HEADLINE_METRICS:
                if metric in metrics:
                    key = (outcome.variant.label, stage, metric)
                    rows.setdefault(key, SummaryRow(*key)).values.append(metrics[metric])
    return list(rows.values())


def format_table(rows: list[SummaryRow]) -> str:
    """One line per grid point, stage and headline metric: mean ± std over seeds (n seeds)."""
    header = ("variant", "stage", "metric", "mean", "± std", "seeds")
    cells = [
        (
            r.variant,
            r.stage,
            r.metric,
            f"{r.mean:.4g}",
            "-" if r.std is None else f"± {r.std:.2g}",
            str(len(r.values)),
        )
        for r in rows
    ]
    widths = [max(len(row[i]) for row in [header, *cells]) for i in range(len(header))]
    lines = []
    for row in [header, *cells]:
        left = "  ".join(c.ljust(w) for c, w in zip(row[:3], widths[:3]))
        right = "  ".join(c.rjust(w) for c, w in zip(row[3:], widths[3:]))
        lines.append(f"{left}  {right}")
    return "\n".join(lines)


def _log_summary(client: mlflow.MlflowClient, result: SweepResult, grid, seeds: int) -> None:
    rows = [
        {
            "variant": r.variant,
            "stage": r.stage,
            "metric": r.metric,
            "mean": r.mean,
            "std": r.std,
            "values": r.values,
        }
        for r in result.summary
    ]
    out = io.StringIO()
    writer = csv.DictWriter(out, ["variant", "stage", "metric", "mean", "std", "seeds"])
    writer.writeheader()
    for r in result.summary:
        writer.writerow(
            {
                "variant": r.variant,
                "stage": r.stage,
                "metric": r.metric,
                "mean": r.mean,
                "std": r.std,
                "seeds": len(r.values),
            }
        )
    client.log_text(result.run_id, out.getvalue(), f"{artefacts.SWEEP_DIR}/summary.csv")
    runs = [{**asdict(o), "variant": o.variant.label, "seed": o.variant.seed} for o in result.outcomes]
    document = {"grid": dict(grid), "seeds": seeds, "runs": runs, "summary": rows}
    client.log_dict(result.run_id, document, f"{artefacts.SWEEP_DIR}/summary.json")
    for key, value in {"runs": len(result.outcomes), "runs_failed": len(result.failed)}.items():
        client.log_metric(result.run_id, key, value)
    if result.summary:
        client.log_figure(result.run_id, summary_figure(result.summary), f"{artefacts.SWEEP_DIR}/summary.png")


def summary_figure(rows: list[SummaryRow]):
    """A panel per stage and metric: a bar per grid point at the mean, ± std, each seed a dot."""
    from matplotlib.figure import Figure

    panels = list(dict.fromkeys((r.stage, r.metric) for r in rows))
    variants = list(dict.fromkeys(r.variant for r in rows))
    columns = min(3, len(panels))
    lines = -(-len(panels) // columns)
    fig = Figure(figsize=(4.5 * columns, 3.2 * lines), layout="constrained")
    for i, (stage, metric) in enumerate(panels):
        ax = fig.add_subplot(lines, columns, i + 1)
        by_variant = {r.variant: r for r in rows if (r.stage, r.metric) == (stage, metric)}
        for x, variant in enumerate(variants):
            if variant in by_variant:
                row = by_variant[variant]
                ax.bar(x, row.mean, yerr=row.std or 0, capsize=4, color="tab:blue", alpha=0.6)
                ax.plot([x] * len(row.values), row.values, "k.", markersize=5)
        ax.set_xticks(range(len(variants)), variants, rotation=20, ha="right", fontsize=7)
        ax.set_title(f"{stage}: {metric}", fontsize=9)
    return fig
