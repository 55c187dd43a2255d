"""The data factory (Section 5, Algorithm 4): storage, the queue and its jobs, campaigns,
training and the model registry, the load gate, the broker and the read models the services
serve. It builds on the domain (:mod:`mentalsim`) and never on :mod:`mentalsim.app`."""
