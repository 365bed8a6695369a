"""The operator's dashboard and the participant's portal: the pages (``views``), their
templates and scripts, and the vendored charting library (``static/vendor``). Their sign-in
sessions are ``app.sessions``; the one-line diagram's layout is ``app.layout``."""
