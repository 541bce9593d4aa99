"""Open the MLflow UI over a store in a real headless browser, check what a user sees, save screenshots.

    python scripts/ui_check.py [--tracking-uri sqlite:///mlflow.db] [--workflow paper] [--out docs/images]

Needs Playwright's Python package (`pip install -e '.[ui]'`) and a Chromium: Debian's
(`apt-get install chromium`, found on PATH), or Playwright's own (`playwright install chromium`).

It starts `mlflow server` over the store on a free loopback port, opens it in headless Chromium, and checks:

1. the experiment's plain address, and the link `lever-flow ui` prints for it: MLflow 3.18 opens the first
   on its GenAI onboarding whatever the experiment's kind (said, not failed: MLflow's choice), the second
   on the runs table, listing the newest workflow run and, expanded, its stage runs;
2. the runs' chart view draws each headline metric the stage runs logged;
3. a train stage run's "Model metrics" tab draws `train/success_rate`, one point per epoch;
4. the two newest finished workflow runs (two seeds, e.g. `lever-flow sweep workflows/paper.yaml --seeds 2`)
   side by side: their train stages' charts, and MLflow's run comparison of all their stage runs.

Each check prints one line, PASS or FAIL. Screenshots go to ``--out``, named after the workflow:
WORKFLOW-experiment.png, -train-charts.png, -seeds-charts.png and -seeds-compare.png. Exit code 0 when
every check passed, 1 when one failed, 2 when the store cannot be used. Not part of `make test`: it needs a
browser, which a new machine does not have.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import mlflow

from lever_flow import tracking
from lever_flow.workflow.engine import stage_results

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_MS = 60_000  # the UI's first page load compiles a large bundle: slow on a busy 2-core machine
VIEWPORT = {"width": 1600, "height": 1000}
GENAI_ONBOARDING = "Send your first trace"  # MLflow 3.18's GenAI overview of an experiment
# the assistant's panel opens by itself on the first visit and covers a third of the page
CLOSED_ASSISTANT = (
    "localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true');"
    "localStorage.setItem('mlflow.assistant.panelOpen_v1', 'false');"
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def mlflow_server(tracking_uri: str, scratch: Path) -> Iterator[str]:
    """``mlflow server`` over the store, in its own process group (stopped with all its workers), its log
    in ``scratch``; its URL."""
    port = free_port()
    log = scratch / "mlflow-server.log"
    command = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", tracking_uri]
    command += ["--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    with log.open("w") as out:
        server = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            if server.poll() is not None:
                _refuse(f"mlflow server exited ({server.returncode}): {_tail(log)}")
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                if time.monotonic() > deadline:
                    _refuse(f"mlflow server did not answer on {url} in 120 s: {_tail(log)}")
            time.sleep(0.5)
        yield url
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


def _refuse(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def _tail(log: Path) -> str:
    lines = log.read_text(errors="replace").strip().splitlines()
    return lines[-1] if lines else "it said nothing"


def workflow_runs(workflow: str, count: int) -> tuple[str, list[mlflow.entities.Run]]:
    """The workflow's experiment id and its ``count`` newest finished workflow runs, newest first."""
    experiment = mlflow.get_experiment_by_name(workflow)
    if experiment is None:
        _refuse(f"no experiment {workflow!r} in {mlflow.get_tracking_uri()}")
    runs = mlflow.search_runs(
        [experiment.experiment_id],
        filter_string=f"tags.`{tracking.tag('workflow')}` = '{workflow}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=count,
        output_format="list",
    )
    if not runs:
        _refuse(f"experiment {workflow!r} has no finished workflow run")
    return experiment.experiment_id, runs


class Checks:
    def __init__(self) -> None:
        self.failed = 0

    def __call__(self, passed: bool, what: str) -> bool:
        print(f"{'PASS' if passed else 'FAIL'}  {what}")
        self.failed += not passed
        return passed


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI") or "sqlite:///mlflow.db"
    )
    parser.add_argument("--workflow", default="paper", help="the workflow (and experiment) to look at")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images", help="where screenshots go")
    parser.add_argument("--chromium", default=shutil.which("chromium"), help="a Chromium executable")
    args = parser.parse_args()

    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("error: Playwright is not installed: pip install -e '.[ui]'", file=sys.stderr)
        return 2
    mlflow.set_tracking_uri(args.tracking_uri)
    experiment_id, runs = workflow_runs(args.workflow, 2)
    newest = runs[0]
    # each workflow run's stage runs, oldest first
    stages_of = {run.info.run_id: [stage for stage, _ in stage_results(run.info.run_id)] for run in runs}
    stages = stages_of[newest.info.run_id]
    train = next((s for s in stages if s.data.tags.get(tracking.tag("kind")) == "train"), None)
    args.out.mkdir(parents=True, exist_ok=True)
    check = Checks()

    with tempfile.TemporaryDirectory() as scratch, mlflow_server(args.tracking_uri, Path(scratch)) as url:
        links = dict(tracking.ui_runs_links(url))
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium)
            context = browser.new_context(viewport=VIEWPORT)
            context.add_init_script(CLOSED_ASSISTANT)
            page = context.new_page()
            page.set_default_timeout(TIMEOUT_MS)

            # 1. the experiment: its plain address, then lever-flow's link to its runs
            page.goto(f"{url}/#/experiments/{experiment_id}")
            onboarding = _wait(page.get_by_text(GENAI_ONBOARDING).first, 20_000)
            print(f"note  the plain address opens on {'GenAI onboarding' if onboarding else 'the runs'}")
            if not check(args.workflow in links, f"`lever-flow ui` links experiment {args.workflow!r}"):
                return 1
            page.goto(links[args.workflow])
            _expand_parents(page, newest)  # a sweep's workflow runs are nested under the sweep's run
            row = page.locator(f'[row-id="{newest.info.run_id}"]').first
            check(_wait(row), f"its link lists workflow run {newest.info.run_id[:8]} in the runs table")
            check(page.get_by_text(GENAI_ONBOARDING).count() == 0, "...not the GenAI onboarding")
            row.locator("button").first.click()  # the +: the stage runs nested under it
            shown = [s for s in stages if _wait(page.locator(f'[row-id="{s.info.run_id}"]').first, 10_000)]
            check(
                len(shown) == len(stages),
                f"expanded, it lists its stage runs ({', '.join(s.info.run_name for s in shown) or 'none'})",
            )
            page.screenshot(path=str(args.out / f"{args.workflow}-experiment.png"))

            # 2. the chart view: a chart per headline metric the stage runs logged
            page.goto(f"{links[args.workflow]}&compareRunsMode=CHART")
            _expand_parents(page, stages[0])  # the charts draw the runs the table shows
            logged = sorted({k for s in stages for k in s.data.metrics if k in tracking.HEADLINE_METRICS})
            drawn = [k for k in logged if _wait(_chart(page, k), 20_000)]
            check(drawn == logged, f"the chart view draws the headline metrics ({len(drawn)} of {logged})")

            # 3. a train stage's own charts: train/success_rate per epoch
            if check(train is not None, "the workflow run has a train stage"):
                metrics = f"#/experiments/{experiment_id}/runs/{train.info.run_id}/model-metrics"
                page.goto(f"{url}/{metrics}?{tracking.UI_MODEL_TRAINING}")
                history = mlflow.MlflowClient().get_metric_history(
                    train.info.run_id, tracking.METRIC_TRAIN_SUCCESS
                )
                check(
                    _wait(_chart(page, tracking.METRIC_TRAIN_SUCCESS)) and len(history) > 1,
                    f"{train.info.run_name}'s charts draw {tracking.METRIC_TRAIN_SUCCESS} "
                    f"({len(history)} epochs logged)",
                )
                page.screenshot(path=str(args.out / f"{args.workflow}-train-charts.png"))

            # 4. two seeds side by side
            if check(len(runs) == 2, f"two finished {args.workflow} workflow runs ({len(runs)} found)"):
                compared = [s for run in runs for s in stages_of[run.info.run_id]]
                trains = urllib.parse.quote(f"tags.`{tracking.tag('kind')}` = 'train'")
                page.goto(f"{links[args.workflow]}&compareRunsMode=CHART&searchFilter={trains}")
                for run in runs:
                    _expand_parents(page, stages_of[run.info.run_id][0])
                check(
                    _wait(_chart(page, tracking.METRIC_TRAIN_SUCCESS)),
                    f"the train stages of both seeds in one chart of {tracking.METRIC_TRAIN_SUCCESS}",
                )
                page.screenshot(path=str(args.out / f"{args.workflow}-seeds-charts.png"))
                query = urllib.parse.urlencode(
                    {
                        "runs": json.dumps([s.info.run_id for s in compared]),
                        "experiments": json.dumps([experiment_id]),
                    }
                )
                page.goto(f"{url}/#/compare-runs?{query}&{tracking.UI_MODEL_TRAINING}")
                check(
                    _wait(page.get_by_text(tracking.METRIC_EVAL_SUCCESS).first),
                    f"MLflow's comparison of their {len(compared)} stage runs shows "
                    f"{tracking.METRIC_EVAL_SUCCESS}",
                )
                page.screenshot(path=str(args.out / f"{args.workflow}-seeds-compare.png"), full_page=True)
            browser.close()
    print(f"screenshots in {args.out}")
    return 1 if check.failed else 0


def _expand_parents(page, run: mlflow.entities.Run) -> None:
    """Click open the rows of ``run``'s parent runs, outermost first, so that its row shows."""
    parents, tags = [], run.data.tags
    while "mlflow.parentRunId" in tags:
        parents.insert(0, tags["mlflow.parentRunId"])
        tags = mlflow.get_run(parents[0]).data.tags
    for parent, child in zip(parents, [*parents[1:], run.info.run_id]):
        row = page.locator(f'[row-id="{parent}"]').first
        if _wait(row) and not _wait(page.locator(f'[row-id="{child}"]').first, 3_000):  # not open yet
            row.locator("button").first.click()


def _chart(page, metric: str):
    """The chart card of ``metric`` on a page of charts, found as a user finds it: by the charts' search
    box (the page draws the cards of its lower sections only once they are scrolled to)."""
    search = page.get_by_placeholder("Search metric charts").first
    if _wait(search, 20_000):
        search.fill(metric)
    return page.locator('[data-testid="experiment-view-compare-runs-card"]').filter(has_text=metric).first


def _wait(locator, timeout: float = TIMEOUT_MS) -> bool:
    """Whether ``locator`` becomes visible within ``timeout`` ms."""
    try:
        locator.wait_for(state="visible", timeout=timeout)
    except Exception:  # Playwright's TimeoutError: not shown
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())
