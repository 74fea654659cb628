"""edgerecon.models: the mathematics of the paper's Sections 4-5, pure (numpy, scipy, gekko; no I/O).

curves (S, A, F, O_k, P_k, C_k and their fits), learning (weight updates), queue (Eq. 3), optimizer
(P3/P4, `solve`), gekko_solver, windows (Section 5.3), controller (plan/assign/observe), audit (the
delivered quality estimated from r = 1 audits on a session without references, issue 21); the
sub-package simulation/ holds workloads, replay and oracle (simulated sessions) and instances (random P3
for the GEKKO-versus-exact study).
"""
