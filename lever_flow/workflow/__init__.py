"""Declarative workflows: YAML stages (train, demonstrate, deploy, explain) run and tracked in MLflow."""
