"""The two Meta-World halves of `insight demo`: the policy server's policy and the robot.

- `policy.MetaWorldPolicy` (`make`): the benchmark's action-token policy behind openpi's policy
  interface, served by `insight openpi-serve --policy insight_sim.demo.policy:make`;
- `robot`: the robot, on the real openpi-client in its own venv (`python -m insight_sim.demo.robot`).

They use the robot SDK (`insight_client`) as any robot would; the rest of `insight_sim` does not.
The command that starts the sidecar, the policy server and the robot is `insight_cli.demo`.
"""
