"""The market's rules as plain functions over a database session: participants, bids (gate
closure, replacement), forecasts and measurements, the bounds of every input, the inputs of a
run, the clearing and its runs, the settlement, the market's state and health, and what is
published read back (prices and dispatch, the day's overview, the feeder's diagram, the
audit log). The HTTP handlers, the pages, the CLI and the scheduler all call these."""
