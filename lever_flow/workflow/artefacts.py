"""Every artefact path of a workflow's runs, relative to a run's artefact root: what stages write and what
downstream stages, ``lever-flow view`` and the benchmarks read. (Inside a folder of reviewed episodes,
``review.py`` owns the layout: its index, its recordings.) Plain strings: importing this loads nothing."""

WORKFLOW = "workflow.yaml"  # the resolved workflow, overrides applied, on the workflow run

# a train stage: the agent whole (networks, optimisers, counters, replay), and its policy as an MLflow model
# that carries the policy alone as an extra file (``save_policy``), what deploy and explain load (MLflow
# copies a model's extra files into its extra_files/ folder)
CHECKPOINT = "checkpoint/agent.pt"
REGISTERED_MODEL = "lever-flow-policy"  # the Model Registry's model whose versions the policies become
POLICY_MODEL = "policy"
POLICY_FILE = "policy.pt"
POLICY_IN_MODEL = f"extra_files/{POLICY_FILE}"
TEST_EPISODES_DIR = "test_episodes"  # the paper's five test episodes, reviewed

DEMONSTRATIONS = "demonstrations/episodes.npz"  # a demonstrate stage's (``Demonstrations.save``)

# a deploy stage: its episodes, reviewed, with review.py's index of them (tests check the two agree); and
# what the emulator said (torque changes, faults)
DEPLOY_EPISODES_DIR = "episodes"
DEPLOY_EPISODES = f"{DEPLOY_EPISODES_DIR}/episodes.json"
EMULATOR_LOG = "emulator.log"

# a measure run (``lever-flow measure``): the round trips and step responses, their plot beside the model's
ARM_MEASUREMENT = "arm/measurement.json"
ARM_MEASUREMENT_PLOT = "arm/step_responses.png"

# an explain stage's folder: DeepExplainer's attributions (handed downstream), the second estimator's, the
# Rerun recording of the attributions, and which deploy run and episode were explained with the checks'
# figures
EXPLAIN_DIR = "explain"
SHAP_VALUES = "shap_values.npz"
SECOND_SHAP_VALUES = "shap_values_second.npz"
# with a memory in the input (agent/history.py): the same, each physical feature summed over its lags
GROUPED_SHAP_VALUES = "shap_values_grouped.npz"
GROUPED_SECOND_SHAP_VALUES = "shap_values_second_grouped.npz"
EXPLAIN_RECORDING = "attributions.rrd"
EXPLAIN_CHECKS = "checks.json"

SWEEP_DIR = "sweep"  # a sweep run's summary.csv, summary.json and summary.png
