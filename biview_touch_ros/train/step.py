"""One pretraining step's student computation, as a single ``nn.Module.forward`` (what DDP wraps).

For a batch of B target-hand windows (direction per sample via ``hand_t``) it evaluates the three
source contexts of the seed's counterfactual correspondence objective with shared parameters:

* ``+``: the synchronized source window;
* ``Delta``: the source hand's window from the same session, shifted in time (from the sampler);
* ``pi``: the synchronized source with its *encoded* region contents permuted by a derangement
  (no region keeps its own content) while the decoder geometry stays fixed.

The encoder runs once over the concatenation [masked target; + source; Delta source] (3B windows)
and the decoder once over the 3B (target, source, perm) triples, then
``branch_error`` / ``biview_objective`` give the loss.

With the ``batch_partner`` Delta sampler (``train/batches.py``) the Delta source of sample b is the
+ source of its batch partner, which is encoded anyway: ``delta_index`` then says, for each sample,
which row of the source encodings is its Delta source, ``source_n`` holds the B + sources followed
by the E extra Delta sources of unpaired samples (E is usually 0), and the encoder runs over
[masked target; sources] = 2B + E windows. The decoder and the loss are unchanged: the same
computation as the 3B path fed with the partner's source as ``shifted_n``, minus the duplicate
encoder pass.

Branches not used by the objective (``no_sync``, ``no_layout``, ``within``) are not computed at
all. The EMA teacher is *not* part of this module: its targets come in as an input (they need no
gradient and must not be touched by DDP).

Shapes: B batch, T frames, C taxels, P patches, K regions, d = d_d.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from biview_touch_ros.model.losses import ObjectiveConfig, biview_objective, branch_error

__all__ = ["PretrainStep", "random_derangements"]


def random_derangements(batch: int, num_regions: int, generator: torch.Generator) -> Tensor:
    """(B, K) long permutations with no fixed point (uniform over derangements, by rejection).

    Raises:
        ValueError: K < 2 (no derangement exists).
    """
    if num_regions < 2:
        raise ValueError(f"a region derangement needs at least 2 regions, got K={num_regions}")
    out = torch.empty(batch, num_regions, dtype=torch.long)
    todo = torch.arange(batch)
    ident = torch.arange(num_regions)
    while todo.numel():
        cand = torch.argsort(torch.rand(todo.numel(), num_regions, generator=generator), dim=1)
        ok = (cand != ident).all(dim=1)
        out[todo[ok]] = cand[ok]
        todo = todo[~ok]
    return out


class PretrainStep(nn.Module):
    """Student side of the BiView-Touch objective.

    Args:
        model: a :class:`~biview_touch_ros.model.biview.BiViewTouch`.
        objective: margins / weights / ablation switches.
        use_sync: compute the Delta branch and include L_sync.
        use_layout: compute the pi branch and include L_layout.

    ``model.cfg.decoder == "within"`` forces both off (no contralateral input: L = L_comp).
    """

    def __init__(self, model: nn.Module, objective: ObjectiveConfig, use_sync: bool, use_layout: bool) -> None:
        super().__init__()
        self.model = model
        self.within = model.cfg.decoder == "within"
        self.use_sync = bool(use_sync) and not self.within
        self.use_layout = bool(use_layout) and not self.within
        self.objective = objective.replace(use_sync=self.use_sync, use_layout=self.use_layout)

    def forward(
        self,
        target_n: Tensor,
        source_n: Tensor,
        shifted_n: Tensor | None,
        hand_t: Tensor,
        masked: Tensor,
        primary: Tensor,
        z_t: Tensor,
        perm: Tensor | None,
        delta_index: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Loss terms of one batch.

        Args:
            target_n: (B, T, C) normalized target-hand windows (complete; the mask hides regions).
            source_n: (B, T, C) normalized synchronized source windows; with ``delta_index``
                (B + E, T, C): the B synchronized sources, then E extra Delta sources.
            shifted_n: (B, T, C) normalized Delta source windows (needed iff ``use_sync`` and no
                ``delta_index`` is given; must be None with ``delta_index``).
            hand_t: (B,) long target hand ids (0 = left, 1 = right).
            masked: (B, P, K) bool hidden target tokens (primary + distractors).
            primary: (B, P, K) bool scored tokens (Omega_b).
            z_t: (B, P, K, d) unit-norm EMA targets of the complete target hand.
            perm: (B, K) long source-region derangements (needed iff ``use_layout``).
            delta_index: (B,) long, ``batch_partner`` only: sample b's Delta source is row
                ``delta_index[b]`` of ``source_n`` (its partner's + source, or one of the extras).

        Returns:
            ``biview_objective`` outputs (``loss``, ``comp``, ``sync``, ``layout``, gaps, hinge
            activity) plus ``e_plus`` (B,) and ``z_hat`` (B, P, K, d) of the + branch (detached).
        """
        B = target_n.shape[0]
        m = self.model
        if delta_index is not None:
            if shifted_n is not None:
                raise ValueError("PretrainStep: give the Delta source as shifted_n or as delta_index, not both")
            if not self.within:
                return self._forward_partner(target_n, source_n, delta_index, hand_t, masked, primary, z_t, perm)
            source_n = source_n[:B]
        if self.use_sync and shifted_n is None:
            raise ValueError("PretrainStep: L_sync is on but no Delta source (shifted_n) was given")
        if self.use_layout and perm is None:
            raise ValueError("PretrainStep: L_layout is on but no source permutation was given")
        if self.within:
            u_t = m.encode(target_n, masked)
            z_hat = m.predict_latent(m.decode(u_t, None, hand_t, mask=masked))
            e_plus = branch_error(z_hat, z_t, primary)
            out = biview_objective(e_plus, None, None, **self.objective.objective_kwargs())
            out.update(e_plus=e_plus.detach(), z_hat=z_hat.detach())
            return out

        windows = [target_n, source_n] + ([shifted_n] if self.use_sync else [])
        no_mask = torch.zeros_like(masked)
        masks = [masked, no_mask] + ([no_mask] if self.use_sync else [])
        u = m.encode(torch.cat(windows), torch.cat(masks))
        u_delta = u[2 * B:3 * B] if self.use_sync else None
        return self._decode_and_score(u[:B], u[B:2 * B], u_delta, hand_t, masked, primary, z_t, perm)

    def _forward_partner(self, target_n: Tensor, source_n: Tensor, delta_index: Tensor, hand_t: Tensor,
                         masked: Tensor, primary: Tensor, z_t: Tensor, perm: Tensor | None) -> dict[str, Tensor]:
        """The ``delta_index`` path: one encoder pass over [masked target; B + E sources]."""
        B = target_n.shape[0]
        m = self.model
        if self.use_layout and perm is None:
            raise ValueError("PretrainStep: L_layout is on but no source permutation was given")
        n_src = source_n.shape[0]
        no_mask = torch.zeros((n_src,) + tuple(masked.shape[1:]), dtype=masked.dtype, device=masked.device)
        u = m.encode(torch.cat([target_n, source_n]), torch.cat([masked, no_mask]))
        u_src = u[B:]
        u_delta = u_src.index_select(0, delta_index.to(u.device)) if self.use_sync else None
        return self._decode_and_score(u[:B], u_src[:B], u_delta, hand_t, masked, primary, z_t, perm)

    def _decode_and_score(self, u_t: Tensor, u_s: Tensor, u_delta: Tensor | None, hand_t: Tensor, masked: Tensor,
                          primary: Tensor, z_t: Tensor, perm: Tensor | None) -> dict[str, Tensor]:
        """Decoder over the (target, source, perm) triples of every used branch, then the loss.

        ``u_t`` (B, P, K, d) masked-target encodings, ``u_s`` (B, P, K, d) synchronized-source
        encodings, ``u_delta`` (B, P, K, d) Delta-source encodings (None iff L_sync is off); both
        forward paths (3B and batch-partner) end here, so they cannot differ after the encoder.
        """
        B = u_t.shape[0]
        m = self.model
        K = masked.shape[-1]
        ident = torch.arange(K, device=u_t.device).expand(B, K)
        branches, sources, perms = ["plus"], [u_s], [ident]
        if self.use_sync:
            branches.append("delta")
            sources.append(u_delta)
            perms.append(ident)
        if self.use_layout:
            branches.append("pi")
            sources.append(u_s)
            perms.append(perm.to(u_t.device))
        n = len(branches)
        r = m.decode(u_t.repeat(n, 1, 1, 1), torch.cat(sources), hand_t.repeat(n), mask=masked.repeat(n, 1, 1),
                     source_perm=torch.cat(perms) if self.use_layout else None)
        z_hat = m.predict_latent(r)
        errors = {name: branch_error(z_hat[i * B:(i + 1) * B], z_t, primary) for i, name in enumerate(branches)}
        out = biview_objective(errors["plus"], errors.get("delta"), errors.get("pi"),
                               **self.objective.objective_kwargs())
        out.update(e_plus=errors["plus"].detach(), z_hat=z_hat[:B].detach())
        return out
