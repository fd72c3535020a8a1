"""The fabric under the coordinator, the workers and the runtime: Zenoh sessions (``zenoh_config``), TLS
certificates and the routers' access control (``tls``), and every key expression (``keys``). It imports
neither the learner nor the coordinator, so ``lpvds worker`` needs only this and the subsystem solver."""
