"""The ``mentalsim`` command (:func:`mentalsim.app.cli.main.main`): the domain's commands in
``main``, the factory's (``up``, ``campaign``, ``worker``, ...) in ``factory``, the trainer's and
the registry's in ``trainer``; what several of them share in ``options`` (option groups) and
``output`` (a result as JSON or for a reader)."""
