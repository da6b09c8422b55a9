"""``Tree``: the batched search tree of MCTS-DPW as a value, and its export to plain data."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Tree"]


@dataclass(frozen=True)
class Tree:
    """B search trees stored as tensors (mctx style). Node 0 is the root; node ids are creation order.

    Attributes:
        mean: Tensor         # (B, N, S) belief mean of each node
        cov: Tensor          # (B, N, S, S) belief covariance of each node
        visits: Tensor       # (B, N) N(b), visits of each belief node
        depth: Tensor        # (B, N) depth (root 0)
        parent: Tensor       # (B, N) parent node (-1 for the root)
        parent_slot: Tensor  # (B, N) action slot of the parent edge (-1 for the root)
        reward: Tensor       # (B, N) reward of the transition into the node
        n_actions: Tensor    # (B, N) actions unlocked at the node
        actions: Tensor      # (B, N, Ka, U) candidate actions, the first n_actions unlocked
        q: Tensor            # (B, N, Ka) Q(b, a): mean of the backed-up returns (0 before any)
        edge_visits: Tensor  # (B, N, Ka) N(b, a)
        n_children: Tensor   # (B, N, Ka) children generated for (b, a)
        size: Tensor         # (B,) number of nodes
        terminal: Tensor     # (B, N) True for a diverged belief (nothing below it)
        terminal_value: Tensor  # (B, N) pessimistic value of the horizon below a terminal node, else 0
    """

    mean: Tensor
    cov: Tensor
    visits: Tensor
    depth: Tensor
    parent: Tensor
    parent_slot: Tensor
    reward: Tensor
    n_actions: Tensor
    actions: Tensor
    q: Tensor
    edge_visits: Tensor
    n_children: Tensor
    size: Tensor
    terminal: Tensor
    terminal_value: Tensor

    @property
    def batch_size(self) -> int:
        return self.visits.shape[0]

    def export(self, row: int = 0) -> dict:
        """Tree ``row`` as plain Python data: ``{"nodes": [...], "edges": [...]}``.

        Each node: id, parent, parent_slot, depth, visits, reward, terminal, terminal_value, mean, cov. Each edge: node, slot, action,
        q, visits, children (node ids). Only the nodes that exist and the unlocked actions are listed.
        """
        n = int(self.size[row])
        nodes = []
        for i in range(n):
            nodes.append({
                "id": i, "parent": int(self.parent[row, i]), "parent_slot": int(self.parent_slot[row, i]),
                "depth": int(self.depth[row, i]), "visits": int(self.visits[row, i]),
                "reward": float(self.reward[row, i]), "terminal": bool(self.terminal[row, i]),
                "terminal_value": float(self.terminal_value[row, i]), "mean": self.mean[row, i].tolist(),
                "cov": self.cov[row, i].tolist(),
            })
        children: dict[tuple[int, int], list[int]] = {}
        for i in range(1, n):
            children.setdefault((nodes[i]["parent"], nodes[i]["parent_slot"]), []).append(i)
        edges = []
        for i in range(n):
            for a in range(int(self.n_actions[row, i])):
                edges.append({
                    "node": i, "slot": a, "action": self.actions[row, i, a].tolist(),
                    "q": float(self.q[row, i, a]), "visits": int(self.edge_visits[row, i, a]),
                    "children": children.get((i, a), []),
                })
        return {"nodes": nodes, "edges": edges}

    def to(self, device) -> "Tree":
        return Tree(**{k: getattr(self, k).to(device) for k in self.__dataclass_fields__})


def empty_like_device(*shape, dtype, device, fill=0) -> Tensor:
    return torch.full(shape, fill, dtype=dtype, device=device)
