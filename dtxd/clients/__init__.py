"""Programs that talk to a running daemon over Zenoh: `dtxd target`, `pattern`, `estop`, `status`, `watch`."""
