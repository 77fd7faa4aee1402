"""The controller of M03 as its own process (``python -m m03_ctrl``), speaking only CAN through
python-can: an MIT-mode client for the motors, the joint encoders and IMU, quintic joint plans
(paper eqs. 8-10) and the joint PD of eqs. 1-2 on a fixed-rate loop on the bus clock. The
paper's virtual-leg controller and DCM planner (issue 9) plug into :mod:`m03_ctrl.control`.
See m03_ctrl/README.md."""
