"""The edge server: live drone streams in, registrations and annotations out.

``create_app(settings)`` (in :mod:`sitelens.server.app`) builds the FastAPI app;
:func:`sitelens.server.runner.serve_in_background` runs it on loopback for the demo and tests.
"""
