"""The trainer service: runs the self-supervised optimisation loop (Algorithm 4) of every
trained campaign, with the domain logic in :mod:`mentalsim.factory.campaigns` and
:mod:`mentalsim.factory.training`."""
