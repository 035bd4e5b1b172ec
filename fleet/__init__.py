"""insight_fleet: what drives a sidecar from outside, for `insight fleet`, benchmarks and tests.

`loadgen` (the fleet simulator: dataset episodes replayed as N robots over gRPC or Zenoh) and
`process` (`insight serve` as a child process on ephemeral ports, and another checkout's sidecar
for the benchmarks that compare engines). Built on the robot SDK and the research datasets; no
module of the sidecar imports it. Installed from the folder `fleet/` under this name.
"""
