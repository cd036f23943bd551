"""Thin HTTP and WebSocket routes, one module per topic; the work happens in :mod:`daisyd.daemon`."""
