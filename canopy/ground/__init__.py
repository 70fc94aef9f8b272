"""The ground station: the operator's view of every vehicle and the commands sent to them.

`view` folds the vehicles' MQTT telemetry into per-vehicle state, `link` is the one MQTT session
(subscribe, send a command, wait for its acknowledgement), `secrets` reads the broker password and
the command token from files or the environment, and `tui` is the Textual terminal UI on top.
"""
