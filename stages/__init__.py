"""Pipeline stages: one module per stage, each declaring itself with `gscd.engine.stage`."""
