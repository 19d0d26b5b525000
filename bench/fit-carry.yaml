# The trip fit's seconds before a loading stop or power cycle carried into the next load while
# the two agree (README, "On hills and in wind": the carried rows). For `vlsd evaluate --config`,
# `vlsd replay --config` or the daemon's own configuration.
aggregation:
  fit:
    carry_sigmas: 2
