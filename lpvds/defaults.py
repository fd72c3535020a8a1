"""The defaults a user sees as flags, in one module that imports nothing: ``lpvds --help`` reads them
without importing numpy or the solvers, and each module that uses one takes it from here (one home
each). Units in brackets."""

#: the certified decay rate ξ of V̇ ≤ −ξV [1/s] (lpvds.subsystem.SolverSettings.xi)
XI = 0.05
#: mixture components per subsystem: an int, or "auto" (BIC over 2..K_MAX) (SolverSettings)
N_COMPONENTS = "auto"
#: the largest K that N_COMPONENTS "auto" tries (SolverSettings.k_max)
K_MAX = 6
#: the same on a closed chain's free joints (the grasp's coordinates: lpvds.chain), where the follower's
#: joints, nonlinear in the free ones, bend the field more (Baxter carry, seeds 0-2: fit 0.062-0.084 with
#: K ≤ 6, 0.015-0.029 with K ≤ 20, in the same 2-3 s)
K_MAX_CHAIN = 20
#: each subsystem's fixed P: "lyapunov", "data" or "best" (SolverSettings.p_init)
P_INIT = "lyapunov"
#: components centred within this radius of the target (scaled units) get --xi-terminal (SolverSettings)
TERMINAL_RADIUS = 0.7
#: what the mixture activations read: "own" or "inputs" (SolverSettings.gating)
GATING = "own"
#: the negotiation's ADMM penalty ρ, which each subsystem's proximal term uses too (SolverSettings.rho,
#: NegotiationSettings.rho)
RHO = 0.3
#: the most supply-rate negotiation rounds (lpvds.negotiation.NegotiationSettings.max_rounds)
MAX_ROUNDS = 6
#: the most training samples, evenly thinned (lpvds.preprocessing)
MAX_POINTS = 4000
#: states sampled by the certificate's V̇ check (lpvds.certificate)
CHECK_SAMPLES = 100_000
#: how long a worker holding a subsystem may stay silent [s] (coordinator.backend)
WORKER_TIMEOUT_S = 10.0
#: the speed factor's bound, the bound it is raised to, and the peak-speed bound it may relax to,
#: × the demonstrated peak (lpvds.speed)
S_MAX = 10.0
S_MAX_RAISED = 100.0
PEAK_RELAXED = 1.2
#: an update keeps a subsystem's solution when the demos added and dropped leave at most this fraction of its
#: velocity energy unexplained by it (:mod:`lpvds.update`)
UPDATE_TOL = 1e-3
