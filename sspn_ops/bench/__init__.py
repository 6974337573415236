"""The benchmark harness behind ``sspn-ops bench`` and benchmarks/: workloads, the timed comparison,
peak memory and the per-call host cost. Built on the ops and backends; nothing below imports it."""
