"""The coverage world of the paper (section IV-A): rules, observations, bounds, baselines.

Pure numpy; no asyncio, MAVLink or MQTT, so training, evaluation and the live service run
the very same code.
"""
