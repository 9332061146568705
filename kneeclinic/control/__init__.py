"""Model-based control on a lifted linear (Koopman) model: condensing, QP solvers, MPC and LQR."""
