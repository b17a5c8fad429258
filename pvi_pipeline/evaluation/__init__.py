"""Closed-loop evaluation: policies (trained runs and sanity policies) in MuJoCo ALOHA tasks.

Online features are built through `data.windows` + `encoders` exactly as extract builds them;
results are `rollouts.parquet` (one row per rollout), `eval_info.json` (LeRobot's shape),
`videos/*.mp4` and `eval_config.json`. `report` turns several eval dirs into tables and charts.
"""
