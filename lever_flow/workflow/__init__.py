"""Declarative workflows: YAML stages (train, deploy, explain) run and tracked in MLflow."""
