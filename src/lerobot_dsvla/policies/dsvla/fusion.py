"""Action queries and state conditioning: the parts between the VLM and the action head.

- :class:`ActionQueryExtractor`: learned queries read the VLM's hidden states through one
  pre-norm cross-attention block per selected layer, all blocks sharing one key/value projection.
- :class:`StateHistoryEncoder`: a unidirectional GRU over the state history; its last hidden
  state summarises it.
- :class:`GatedFiLM`: the state gates the pooled query feature, and the pair predicts a FiLM
  scale and shift applied to every query.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class CrossAttentionBlock(nn.Module):
    """``Q' = Q + MHA(LN(Q), K, K)``, then ``Q = Q' + MLP(LN(Q'))``, on already projected keys ``K``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, dim * mlp_ratio), nn.GELU(), nn.Linear(dim * mlp_ratio, dim))

    def forward(self, queries: Tensor, keys: Tensor, key_padding_mask: Tensor | None) -> Tensor:
        attended, _ = self.attn(self.norm_q(queries), keys, keys, key_padding_mask=key_padding_mask)
        queries = queries + attended
        return queries + self.mlp(self.norm_mlp(queries))


class ActionQueryExtractor(nn.Module):
    """Learned action queries that extract action-relevant features from VLM hidden states.

    Block ``l`` attends to ``K_l = H_l W_p + b_p``, the ``l``-th selected hidden state through one
    projection shared by all blocks (the method's single ``W_p``).

    Args:
        num_queries: Number of queries (one per action of a chunk).
        dim: Query width.
        kv_dim: Width of the VLM hidden states.
        num_layers: Number of selected VLM layers (one block each).
        num_heads: Attention heads.
        mlp_ratio: MLP hidden width as a multiple of ``dim``.
    """

    def __init__(
        self, num_queries: int, dim: int, kv_dim: int, num_layers: int, num_heads: int, mlp_ratio: int
    ) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * 0.02)
        self.kv_proj = nn.Linear(kv_dim, dim)
        self.blocks = nn.ModuleList(CrossAttentionBlock(dim, num_heads, mlp_ratio) for _ in range(num_layers))

    def _load_from_state_dict(self, state_dict: dict[str, Tensor], prefix: str, *args: object) -> None:
        # Checkpoints written before the projection was shared hold one per block. With a single
        # block it is the shared one; with several, they cannot be merged without changing the model.
        old = [k for k in state_dict if k.startswith(f"{prefix}blocks.") and ".kv_proj." in k]
        if old:
            per_block = {k.split(".kv_proj.")[0] for k in old}
            if len(per_block) > 1:
                raise RuntimeError(
                    f"This checkpoint has a separate key/value projection in each of its {len(per_block)} "
                    "query blocks (saved by lerobot-dsvla before 0.2); the model now shares one projection "
                    "W_p across blocks, as the method defines. Retrain, or load it with lerobot-dsvla 0.1."
                )
            for key in old:
                state_dict[f"{prefix}kv_proj.{key.split('.kv_proj.')[1]}"] = state_dict.pop(key)
        super()._load_from_state_dict(state_dict, prefix, *args)

    def forward(self, hidden_states: list[Tensor], attention_mask: Tensor) -> Tensor:
        """Args:
            hidden_states: One [B, L, kv_dim] tensor per block.
            attention_mask: [B, L], True on real tokens.

        Returns:
            Z: [B, num_queries, dim].
        """
        if len(hidden_states) != len(self.blocks):
            raise ValueError(f"Expected {len(self.blocks)} hidden-state tensors, got {len(hidden_states)}.")
        batch = hidden_states[0].shape[0]
        queries = self.queries.unsqueeze(0).expand(batch, -1, -1)
        padding = ~attention_mask
        for block, hidden in zip(self.blocks, hidden_states, strict=True):
            queries = block(queries, self.kv_proj(hidden.to(queries.dtype)), padding)
        return queries


class StateHistoryEncoder(nn.Module):
    """Unidirectional GRU over the state history; returns the last layer's final hidden state."""

    def __init__(self, state_dim: int, hidden_size: int, num_layers: int) -> None:
        super().__init__()
        self.gru = nn.GRU(state_dim, hidden_size, num_layers=num_layers, batch_first=True)

    def forward(self, states: Tensor) -> Tensor:
        """Args:
            states: [B, H, state_dim], oldest first.

        Returns:
            h_S: [B, hidden_size].
        """
        _, hidden = self.gru(states)
        return hidden[-1]


def _film_mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.LayerNorm(in_dim), nn.Linear(in_dim, in_dim), nn.ReLU(), nn.Linear(in_dim, out_dim)
    )


class GatedFiLM(nn.Module):
    """State-conditioned, gated feature-wise modulation of the action queries.

    ``p_Z = ReLU(W_Z LN(mean_q Z))``, ``p_S = ReLU(W_S LN(h_S))``,
    ``p'_Z = p_Z * sigmoid(W_g p_S + b_g)``, ``[gamma, beta] = MLPs([p'_Z; p_S])``,
    ``X = Z (1 + gamma) + beta``.

    The scale and shift MLPs end in zero-initialised layers, so training starts from ``X = Z``.
    """

    def __init__(self, query_dim: int, state_dim: int, proj_dim: int) -> None:
        super().__init__()
        self.query_proj = nn.Sequential(nn.LayerNorm(query_dim), nn.Linear(query_dim, proj_dim), nn.ReLU())
        self.state_proj = nn.Sequential(nn.LayerNorm(state_dim), nn.Linear(state_dim, proj_dim), nn.ReLU())
        self.state_gate = nn.Linear(proj_dim, proj_dim)
        self.gamma = _film_mlp(2 * proj_dim, query_dim)
        self.beta = _film_mlp(2 * proj_dim, query_dim)
        for mlp in (self.gamma, self.beta):
            nn.init.zeros_(mlp[-1].weight)
            nn.init.zeros_(mlp[-1].bias)

    def forward(self, queries: Tensor, state_feature: Tensor) -> Tensor:
        """Args:
            queries: Z [B, Q, query_dim].
            state_feature: h_S [B, state_dim].

        Returns:
            X [B, Q, query_dim].
        """
        p_z = self.query_proj(queries.mean(dim=1))
        p_s = self.state_proj(state_feature)
        gated = p_z * torch.sigmoid(self.state_gate(p_s))
        joint = torch.cat([gated, p_s], dim=-1)
        gamma = self.gamma(joint).unsqueeze(1)
        beta = self.beta(joint).unsqueeze(1)
        return queries * (1 + gamma) + beta
