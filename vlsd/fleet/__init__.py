"""Fleet scale: many trucks' logs replayed as a batch into one table of trips (`vlsd fleet`).

`trips.log_trips` is the per-log task (a log's path -> its trip rows), `engine` runs it over a
batch (in this process or as Ray tasks), `table` reads and writes the Parquet/CSV table,
`report` prints the summary and plots it, `simulate` writes a simulated fleet to try it on.
"""
