"""The research pipeline, built on the runtime in `insight_core`: what only researchers need.

Rollout records and datasets (`records`, `datasets`, `dataset_writer`, `npz_io`, `splits`,
`batches`), training (`train_config`, `train`), the CP baseline and the paper's protocol
(`conformal`, `metrics`, `eval_config`, `evaluate`, `evalstats`, `pipeline`, `report`, `plots`),
synthetic data (`synthetic`), and the offline half of the data flywheel (`from_recordings`,
`lerobot_io`, `promote`). Imports point one way: these modules use `insight_core`'s runtime;
no runtime module imports this package (tests/test_layering.py).
"""
