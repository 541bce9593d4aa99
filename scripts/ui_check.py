"""Open the MLflow UI over a store in a real headless browser, check what a user sees, save screenshots.

    python scripts/ui_check.py [--tracking-uri sqlite:///mlflow.db] [--workflow paper] [--out docs/images]

Needs Playwright's Python package (`pip install -e '.[ui]'`) and a Chromium: Debian's
(`apt-get install chromium`, found at /usr/bin/chromium), or Playwright's own (`playwright install chromium`).

It starts `mlflow server` over the store on a free loopback port, opens it in headless Chromium, and checks:

1. the workflow's experiment opens on its runs (not on MLflow 3's GenAI onboarding), listing the newest
   workflow run and, under it, its stage runs, with the headline metrics as columns;
2. a train stage run's "Model metrics" tab draws `train/success_rate`, one point per epoch;
3. the two newest workflow runs (two seeds, e.g. of `lever-flow sweep workflows/paper.yaml --seeds 2`),
   compared side by side: their stage runs' parameters and metrics in MLflow's run comparison.

Each check prints one line, PASS or FAIL; the screenshots go to ``--out`` (experiment.png, train-charts.png,
compare-seeds.png). Exit code 0 when every check passed, 1 when one failed, 2 when the store cannot be used.
Not part of `make test`: it needs a browser, which a new machine does not have.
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
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import mlflow

from lever_flow import tracking

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_MS = 60_000  # the UI's first page load compiles a large bundle: slow on a busy 2-core machine
VIEWPORT = {"width": 1600, "height": 1000}
GENAI_ONBOARDING = "Send your first trace"  # what MLflow 3 shows an experiment not tagged as model training


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def mlflow_server(tracking_uri: str, log: Path) -> Iterator[str]:
    """``mlflow server`` over the store, in its own process group (stopped with all its workers); its URL."""
    port = free_port()
    command = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", tracking_uri]
    command += ["--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    with log.open("w") as out:
        server = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            if server.poll() is not None:
                raise SystemExit(f"error: mlflow server exited with code {server.returncode}; see {log}")
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit(
                        f"error: mlflow server did not answer on {url} in 120 s; see {log}"
                    ) from None
            time.sleep(0.5)
        yield url
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


def workflow_runs(workflow: str, count: int) -> tuple[str, list[mlflow.entities.Run]]:
    """The workflow's experiment id and its ``count`` newest finished workflow runs, newest first."""
    experiment = mlflow.get_experiment_by_name(workflow)
    if experiment is None:
        raise SystemExit(f"error: no experiment {workflow!r} in {mlflow.get_tracking_uri()}")
    runs = mlflow.search_runs(
        [experiment.experiment_id],
        filter_string=f"tags.`{tracking.tag('workflow')}` = '{workflow}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=count,
        output_format="list",
    )
    if not runs:
        raise SystemExit(f"error: experiment {workflow!r} has no finished workflow run")
    return experiment.experiment_id, runs


def stage_runs(experiment_id: str, parent: mlflow.entities.Run) -> list[mlflow.entities.Run]:
    """A workflow run's stage runs, oldest first."""
    return mlflow.search_runs(
        [experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'",
        order_by=["attributes.start_time ASC"],
        output_format="list",
    )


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
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images", help="where the screenshots go")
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
    stages = stage_runs(experiment_id, newest)
    train = next((s for s in stages if s.data.tags.get(tracking.tag("kind")) == "train"), None)
    args.out.mkdir(parents=True, exist_ok=True)
    check = Checks()

    with mlflow_server(args.tracking_uri, args.out / "mlflow-server.log") as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=args.chromium)
        page = browser.new_page(viewport=VIEWPORT)
        page.set_default_timeout(TIMEOUT_MS)

        # 1. the experiment page: its runs, the workflow run's stages under it, the headline metrics
        page.goto(f"{url}/#/experiments/{experiment_id}")
        table = page.locator(".ag-root").first  # the runs table (ag-grid)
        check(table.is_visible() if _wait(table) else False, "the experiment opens on its runs table")
        check(page.get_by_text(GENAI_ONBOARDING).count() == 0, "not on the GenAI onboarding page")
        row = page.locator(f'[row-id="{newest.info.run_id}"]').first
        check(_wait(row), f"the workflow run {newest.info.run_name} ({newest.info.run_id[:8]}) is listed")
        expand = row.locator("button").first
        if expand.count():
            expand.click()
        shown = [s for s in stages if _wait(page.locator(f'[row-id="{s.info.run_id}"]').first, 10_000)]
        check(
            len(shown) == len(stages),
            f"its stage runs are listed under it: {', '.join(s.info.run_name for s in shown) or 'none'} "
            f"of {', '.join(s.info.run_name for s in stages)}",
        )
        headers = page.locator(".ag-header-cell-text").all_inner_texts()
        logged = {k for s in stages for k in s.data.metrics if k in tracking.HEADLINE_METRICS}
        missing = sorted(k for k in logged if k not in headers)
        check(
            not missing,
            f"the headline metrics are columns ({len(logged)} logged; missing: {missing or 'none'})",
        )
        page.screenshot(path=str(args.out / "experiment.png"))

        # 2. a train stage's charts: train/success_rate per epoch
        if check(train is not None, "the workflow run has a train stage"):
            page.goto(f"{url}/#/experiments/{experiment_id}/runs/{train.info.run_id}/model-metrics")
            chart = page.locator('[data-testid="experiment-view-compare-runs-card"]').filter(
                has_text=tracking.METRIC_TRAIN_SUCCESS
            )
            epochs = len(
                mlflow.MlflowClient().get_metric_history(train.info.run_id, tracking.METRIC_TRAIN_SUCCESS)
            )
            check(_wait(chart.first), f"{train.info.run_name}'s charts draw {tracking.METRIC_TRAIN_SUCCESS}")
            check(epochs > 1, f"... one point per epoch ({epochs} logged)")
            page.screenshot(path=str(args.out / "train-charts.png"))

        # 3. two seeds side by side
        if check(
            len(runs) == 2, f"two finished {args.workflow} workflow runs to compare ({len(runs)} found)"
        ):
            compared = [s for run in runs for s in stage_runs(experiment_id, run)]
            query = urllib.parse.urlencode(
                {
                    "runs": json.dumps([s.info.run_id for s in compared]),
                    "experiments": json.dumps([experiment_id]),
                }
            )
            page.goto(f"{url}/#/compare-runs?{query}")
            check(
                _wait(page.get_by_text(tracking.METRIC_EVAL_SUCCESS).first),
                f"the comparison of {len(compared)} stage runs lists {tracking.METRIC_EVAL_SUCCESS}",
            )
            page.screenshot(path=str(args.out / "compare-seeds.png"), full_page=True)
        browser.close()
    print(f"screenshots in {args.out}")
    return 1 if check.failed else 0


def _wait(locator, timeout: float = TIMEOUT_MS) -> bool:
    """Whether ``locator`` becomes visible within ``timeout`` ms."""
    try:
        locator.wait_for(state="visible", timeout=timeout)
    except Exception:  # Playwright's TimeoutError: not shown
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())
