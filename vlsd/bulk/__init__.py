"""The bulk path: a whole log at a time, as arrays, for batch work (`vlsd fleet replay`).

- `frames`: a log read into arrays (candump -L parsed by array operations, BLF and ASC by
  `blf` and `asc` where they can be, python-can's readers otherwise) and the tracked groups
  decoded by array bit operations; `text`: the word-at-a-time parsing the text readers share;
- `pipeline`: `BulkPipeline`, the streaming pipeline's semantics over the whole log (each
  signal's state worked out by arrays, the pipeline's own gate and windows at the ticks);
- `replay`: `BulkSession` (the daemon's session on the bulk pipeline, the model run on many
  windows at once) and `replay_bulk`, the same report as `vlsd.replay.run_replay` (masses
  within the batched model's rounding, `difference`);
- `trips`: `bulk_log_trips`, the same rows as `vlsd.fleet.trips.log_trips`.

The daemon and `vlsd replay` keep the streaming path; nothing here is imported by them.
"""
