"""The MuJoCo twin of the arm and the Wadaiko, and (from the drivers issue) the device twins."""
