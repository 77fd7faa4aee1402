"""The paper's controller (virtual-leg joint control, DCM foot placement). Runs as its own process
and talks to the motors only over CAN through python-can."""
