"""The operator's web view: the swarm on a live map in the browser (docs/operator.md).

``model``: what the page shows (mission geometry, drones, points, log), fed by ``bus``
(the operator's bus client, read-only, plus start/abort); ``server``: a small asyncio
HTTP server (the page, server-sent events, start/abort with a token and read-only by
default); ``replay``: a finished sim run's logs and tlogs as a timeline for the same page.
"""
