"""The market's rules as plain functions over a database session: participants, bids (gate
closure, replacement), forecasts and measurements, the inputs of a run, the clearing and the
settlement. The HTTP handlers, the CLI and the scheduler all call these."""
