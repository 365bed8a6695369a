"""The market seen as an OpenADR 3.1 VTN (``/openadr3``): one program per feeder, each
run's LMPs as ``PRICE`` events targeted per bus, VENs and resources mapped onto
participants, reports of measured usage, and subscriptions whose webhooks are called when a
run publishes new events."""
