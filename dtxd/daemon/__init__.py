"""The daemon shell around the control core: Zenoh bridge, telemetry, status, notify, view feed."""
