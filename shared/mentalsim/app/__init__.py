"""The applications on top of the factory: the ``mentalsim`` CLI, the benchmarks, the
experiments (the paper's reproduction and its report, the data sets), the soak and the embedded
supervisor that runs the factory on one machine."""
