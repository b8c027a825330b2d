"""Device drivers: the XM430 servo bus, the D435 camera and the microphone."""
