"""mentalsim: damage-avoiding manipulation planning by mental simulation.

The modules follow the paper (T. Doernbach, *Self-Supervised Damage-Avoiding Manipulation
Strategy Optimization via Mental Simulation*; ``docs/references.md#the-paper``):

- :mod:`mentalsim.catalogue`, :mod:`mentalsim.scenarios`: objects and workspaces (Section 2.1)
- :mod:`mentalsim.scene`: the scene model and its JSON format
- :mod:`mentalsim.generation`: training scene generation (Section 2.2)
- :mod:`mentalsim.simulation`: the physics removal simulation (Algorithm 3, lines 3-9)
- :mod:`mentalsim.cost`: weighted swept convex volume (Algorithm 1, Eq. 3.1-3.3)
- :mod:`mentalsim.planner`: the pruned search tree (Algorithms 2-3, Section 6.1.4)
- :mod:`mentalsim.repetitions`: repeated noisy plans and preference weights (Sections 4.5, 6.2.3)
- :mod:`mentalsim.clustering`: scenes with more than four objects (Section 6.1.3)
- :mod:`mentalsim.features`: the scene features of Table 1, with :mod:`mentalsim.spatial_relations`
  (attentional vector sum, Section 4.3.1) and :mod:`mentalsim.visibility` (Section 4.3.2)
- :mod:`mentalsim.ranking`, :mod:`mentalsim.metrics`: label ranking by pairwise comparison,
  Kendall's tau and the preference-weighted tau_w (Section 4.1, 4.5)
"""

from importlib.metadata import version

__version__ = version("mentalsim")  # pyproject.toml's
