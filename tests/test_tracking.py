"""What lever_flow.tracking sets up for MLflow in every process that tracks."""

import lever_flow.tracking  # noqa: F401  (what every command imports before it tracks)


def test_mlflow_looking_for_spark_takes_no_import_lock_that_a_cut_stop_could_leave_held():
    """A stop that cut pyspark.sql's import left its module lock held, and MLflow's system-metrics thread,
    looking for a Spark session next, waited for it forever (a stopped deploy hung so)."""
    import importlib._bootstrap
    import threading

    from mlflow.utils._spark_utils import _get_active_spark_session

    held = importlib._bootstrap._ModuleLockManager("pyspark.sql")  # as a cut import leaves it
    held.__enter__()
    try:
        looked = threading.Thread(target=_get_active_spark_session, daemon=True)
        looked.start()
        looked.join(timeout=5)
        assert not looked.is_alive()
    finally:
        held.__exit__(None, None, None)
