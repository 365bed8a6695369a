"""The operator's dashboard and the participant's portal: pages, sign-in sessions, the
one-line diagram's layout and the vendored charting library (``static/vendor``)."""
