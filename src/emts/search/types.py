"""Typed containers of the batched tree search (no network, no environment, no torch).

Shape letters used throughout ``emts.search``:

* ``B`` -- batch: independent roots searched together;
* ``K`` -- children per node (``num_samples``: sampled skills / actions, or all discrete actions);
* ``A`` -- action width (latent-skill dimension, continuous-action dimension, or 1 for a
  discrete index stored as a float);
* ``N`` -- node slots per root, ``num_simulations + 1`` (slot 0 is the root; every
  simulation adds at most one node);
* ``E`` -- trailing shape of one embedding (flattened to ``D = prod(E)`` inside the tree).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

NORMALIZATIONS = ("tree", "node", "none")
ROOT_SELECTIONS = ("puct", "gumbel")
UNVISITED_VALUES = ("zero", "parent")


class RootOutput(NamedTuple):
    """What the representation + prediction networks say about the B roots."""

    prior_logits: np.ndarray  # [B, K] float: log-prior of each root child (any offset; -inf = never)
    value: np.ndarray  # [B] float: predicted value of each root
    embedding: np.ndarray  # [B, *E] float32: latent state of each root (plain array)
    actions: np.ndarray  # [B, K, A] float32: the K children's actions (skill z / action / index)
    valid: np.ndarray | None = None  # [B, K] bool: children that exist (None = all)


class RecurrentOutput(NamedTuple):
    """What the dynamics + prediction networks say about one new node per root.

    ``discount`` is the model's continuation factor: 1 = the episode goes on, 0 = the
    transition into the node ended the episode. The search multiplies it by
    ``SearchSettings.discount`` to get the edge discount.
    """

    reward: np.ndarray  # [B] float: reward of the transition parent -> new node
    discount: np.ndarray  # [B] float: continuation (0 = terminal, 1 = not)
    prior_logits: np.ndarray  # [B, K] float: log-prior of the new node's K children
    value: np.ndarray  # [B] float: predicted value of the new node
    actions: np.ndarray  # [B, K, A] float32: the new node's K children's actions
    valid: np.ndarray | None = None  # [B, K] bool: children that exist (None = all)


class Tree(NamedTuple):
    """The search tree of B roots as fixed-size arrays (node 0 is the root).

    Node values are running means of the bootstrapped returns backed up through the node
    (the root starts with one visit worth its network value, every new node with one visit
    worth its network value -- the mctx convention). Edge quantities live on the parent:
    ``Q(p, a) = children_rewards[p, a] + children_discounts[p, a] * children_values[p, a]``.
    """

    node_visits: np.ndarray  # [B, N] int32: visits of each node (0 = slot unused)
    node_values: np.ndarray  # [B, N] float64: mean backed-up value of each node
    node_raw_values: np.ndarray  # [B, N] float64: network value at expansion (0 if terminal)
    node_parents: np.ndarray  # [B, N] int32: parent node (-1 for the root / unused)
    node_actions: np.ndarray  # [B, N] int32: child index in the parent (-1 for the root)
    node_depth: np.ndarray  # [B, N] int32: edges from the root
    node_terminal: np.ndarray  # [B, N] bool: the edge into the node ended the episode
    children_index: np.ndarray  # [B, N, K] int32: node id of each child (-1 = not expanded)
    children_prior: np.ndarray  # [B, N, K] float64: normalised prior used by pUCT (0 = invalid)
    children_valid: np.ndarray  # [B, N, K] bool: child exists
    children_visits: np.ndarray  # [B, N, K] int32: visits of each child
    children_rewards: np.ndarray  # [B, N, K] float64: reward of the edge (after expansion)
    children_discounts: np.ndarray  # [B, N, K] float64: settings.discount * model continuation
    children_values: np.ndarray  # [B, N, K] float64: mirror of the child's node_values
    children_actions: np.ndarray  # [B, N, K, A] float32: action of each child
    embeddings: np.ndarray  # [B, N, D] float32: flattened embedding of each expanded node
    min_max: np.ndarray  # [B, 2] float64: per-root (min, max) of edge Q ("tree" normalisation)
    num_nodes: np.ndarray  # [B] int32: node slots in use (next free slot)


class SearchOutput(NamedTuple):
    """Result of ``search`` for the B roots."""

    visit_counts: np.ndarray  # [B, K] int32: visits of each root child
    root_q: np.ndarray  # [B, K] float64: Q of each root child (0 where unvisited)
    root_value: np.ndarray  # [B] float64: mean backed-up value of the root
    children_actions: np.ndarray  # [B, K, A] float32: the root children's actions
    root_prior: np.ndarray  # [B, K] float64: root prior used by pUCT (after Dirichlet noise)
    root_valid: np.ndarray  # [B, K] bool: root children that exist
    tree: Tree  # the whole tree, for inspection
    chosen: np.ndarray | None = None  # [B] int64: the Gumbel root's action (None with a pUCT root)
    improved_policy: np.ndarray | None = None  # [B, K] float64: softmax(logits + sigma(completed q)) (Gumbel)


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """Hyper-parameters of one search (immutable).

    * ``normalization``: how Q enters pUCT. ``"tree"`` (default, MuZero): one min-max over
      every edge Q backed up in the root's tree (seeded with ``value_bounds`` if given);
      ``"node"`` (mctx): min-max over the node's visited children's Q and the node's own
      value; ``"none"``: raw Q. Normalised values are ``(q - min) / max(max - min, 1e-8)``
      clipped to [0, 1]; with no statistics yet they are 0. (MuZero's pseudocode returns the
      raw Q while max == min; here that case gives 0, so a constant reward never outweighs
      the prior term.)
    * ``unvisited_value``: normalised Q of an unvisited child: ``"zero"`` (MuZero) or
      ``"parent"`` (the parent's mean value, normalised like any Q; mctx).
    * ``root_selection``: ``"puct"`` (MuZero) or ``"gumbel"`` (Gumbel MuZero's root: the
      ``max_considered`` best children by ``g + logits``, ``g ~ gumbel_scale * Gumbel(0, 1)``,
      share the simulations by sequential halving and the search itself picks the action,
      ``SearchOutput.chosen``; Dirichlet noise is not added). ``gumbel_scale`` 0 = greedy.
      ``value_scale`` (mctx's ``c_scale``) weighs the rescaled Q against the prior logits in
      ``sigma(q) = (50 + max N) * value_scale * q``, in the choice and the improved policy.
    * ``max_depth``: most edges one simulation descends (None = unlimited). An already
      expanded node reached at ``max_depth`` is re-evaluated with its stored network value.
    * ``root_dirichlet_alpha`` / ``root_exploration_fraction``: root noise
      ``(1 - fraction) * prior + fraction * Dirichlet(alpha)`` over the valid children;
      fraction 0 disables it (use 0 for evaluation).
    """

    num_simulations: int = 100  # S
    num_samples: int = 20  # K: children per node
    discount: float = 0.997
    pb_c_init: float = 1.25  # c1
    pb_c_base: float = 19652.0  # c2
    root_dirichlet_alpha: float = 0.3
    root_exploration_fraction: float = 0.25
    normalization: str = "tree"
    value_bounds: tuple[float, float] | None = None
    unvisited_value: str = "zero"
    max_depth: int | None = None
    root_selection: str = "puct"
    max_considered: int = 16  # m (Gumbel MuZero / mctx default)
    gumbel_scale: float = 1.0
    value_scale: float = 0.1  # c_scale of a Gumbel root's sigma(q) (mctx: 0.1): the weight of Q against the prior

    def __post_init__(self) -> None:
        if int(self.num_simulations) < 1:
            raise ValueError(f"num_simulations must be >= 1, got {self.num_simulations}")
        if int(self.num_samples) < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        if not 0.0 <= float(self.discount) <= 1.0:
            raise ValueError(f"discount must lie in [0, 1], got {self.discount}")
        if float(self.pb_c_base) <= 0.0:
            raise ValueError(f"pb_c_base must be > 0, got {self.pb_c_base}")
        if not 0.0 <= float(self.root_exploration_fraction) <= 1.0:
            raise ValueError(f"root_exploration_fraction must lie in [0, 1], got {self.root_exploration_fraction}")
        if float(self.root_exploration_fraction) > 0.0 and float(self.root_dirichlet_alpha) <= 0.0:
            raise ValueError(f"root_dirichlet_alpha must be > 0 when noise is on, got {self.root_dirichlet_alpha}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        if self.unvisited_value not in UNVISITED_VALUES:
            raise ValueError(f"unvisited_value must be one of {UNVISITED_VALUES}, got {self.unvisited_value!r}")
        if self.value_bounds is not None and not float(self.value_bounds[0]) <= float(self.value_bounds[1]):
            raise ValueError(f"value_bounds must be (low, high) with low <= high, got {self.value_bounds}")
        if self.root_selection not in ROOT_SELECTIONS:
            raise ValueError(f"root_selection must be one of {ROOT_SELECTIONS}, got {self.root_selection!r}")
        if int(self.max_considered) < 1:
            raise ValueError(f"max_considered must be >= 1, got {self.max_considered}")
        if float(self.gumbel_scale) < 0.0:
            raise ValueError(f"gumbel_scale must be >= 0, got {self.gumbel_scale}")
        if float(self.value_scale) < 0.0:
            raise ValueError(f"value_scale must be >= 0, got {self.value_scale}")
        if self.max_depth is not None and int(self.max_depth) < 1:
            raise ValueError(f"max_depth must be >= 1 or None, got {self.max_depth}")
