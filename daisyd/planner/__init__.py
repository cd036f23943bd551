"""The high level: coarse models of the primitives, the MPC planner over primitive sequences, the goal
runner, the PETS baseline and the paper's goal experiments."""
