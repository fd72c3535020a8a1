"""The learned DS driving a simulated Franka Panda (Pinocchio) at 1 kHz, shown in Rerun."""
