"""What runs before control: random-torque data collection and the dataset format (training is in dtxnet/)."""
