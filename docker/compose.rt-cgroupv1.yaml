# Real-time budget for hosts on cgroup v1 (docker info: "Cgroup Version: 1"). There a
# container's cpu.rt_runtime_us is 0 unless given one, and SCHED_FIFO is refused whatever
# its capabilities and rlimits (the plant then logs "scheduling normal (SCHED_FIFO 10
# refused: … cpu.rt_runtime_us is 0 …)"). Use with a daemon started with a budget to share:
#   dockerd --cpu-rt-runtime=950000          (or "cpu-rt-runtime": 950000 in daemon.json)
#   docker compose -f docker/compose.yaml -f docker/compose.rt-cgroupv1.yaml up
# Not in compose.yaml itself: on cgroup v2 (most hosts today) docker refuses to start a
# container that sets cpu_rt_runtime, and SCHED_FIFO needs no budget there.
services:
  plant:
    cpu_rt_runtime: 400000     # µs of real-time CPU per 1 s period
  bridge:
    cpu_rt_runtime: 400000
  bridge-lab:
    cpu_rt_runtime: 400000
