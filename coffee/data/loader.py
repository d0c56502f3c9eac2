"""``ResumableDataLoader``: a training loader that Lightning resumes mid-epoch without redoing batches."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader

__all__ = ["ResumableDataLoader"]


class ResumableDataLoader(DataLoader):
    """A ``DataLoader`` whose place in the epoch goes into the checkpoint.

    Lightning saves ``state_dict()`` of a loader that has one with the training state and hands it back
    through ``load_state_dict`` on resume. A plain loader would start the interrupted epoch over (its
    first batches trained twice, its last ones never, since Lightning ends the epoch by count); this one
    skips the batches already trained on, by index, so none of them is read again.

    That needs the same order as before the interruption. A ``DistributedSampler`` (what Lightning puts in
    under DDP) derives it from its seed and the epoch; a ``RandomSampler`` from its generator, so give the
    sampler one of its own (``RandomSampler(data, generator=...)``; not the loader's ``generator``, which
    also draws the workers' seeds between epochs): its state is saved too. A shuffling sampler on torch's
    global generator gets a new order after a resume, and the skipped batches are then not the ones
    trained on.

    Takes ``DataLoader``'s arguments unchanged (so that Lightning can rebuild it around its own samplers).
    """

    def state_dict(self) -> dict[str, Any]:
        """``{"batches": batches handed out this epoch, "order": the generator state to resume from}``:
        the state at the epoch's start within it, the state now at its end (what the next epoch draws from).
        """
        order = _ReplayableIndices.of(self)
        batches = int(self.__dict__.get("_served", 0))
        within = 0 < batches < len(self)
        state = order.start_state if within else order.state()
        return {"batches": batches if within else 0, "order": state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Go on after ``state["batches"]`` batches of an epoch whose order ``state["order"]`` gives.

        Raises:
            ValueError: the state is not one of ``state_dict``.
        """
        if not isinstance(state, dict) or not isinstance(state.get("batches"), int) or state["batches"] < 0:
            raise ValueError(f"not a ResumableDataLoader state: {state!r}")
        order = _ReplayableIndices.of(self)
        if state["batches"] >= len(self):  # the data changed under the run: start the epoch afresh
            order.skip, order.replay_state = 0, None
        else:
            order.skip, order.replay_state = state["batches"], state.get("order")

    def __iter__(self) -> Iterator[Any]:
        # Counted as handed out (not as the workers fetch ahead): what the trainer has trained on.
        self.__dict__["_served"] = _ReplayableIndices.of(self).skip
        for batch in super().__iter__():
            self.__dict__["_served"] += 1
            yield batch

    @property
    def _index_sampler(self) -> _ReplayableIndices:
        # Where the loader's iterators draw their indices from: the batch sampler (or sampler), wrapped.
        return _ReplayableIndices.of(self)


class _ReplayableIndices:
    """A loader's batch sampler (or sampler) that skips the first batches of a resumed epoch."""

    def __init__(self, base: Any, generator: torch.Generator | None):
        self.base, self.generator = base, generator
        self.skip = 0
        self.start_state: torch.Tensor | None = None
        self.replay_state: torch.Tensor | None = None

    @classmethod
    def of(cls, loader: DataLoader) -> _ReplayableIndices:
        base = loader.batch_sampler if loader.batch_sampler is not None else loader.sampler
        wrapped = loader.__dict__.get("_replayable")
        if wrapped is None or wrapped.base is not base:
            sampler = getattr(base, "sampler", base)
            wrapped = cls(base, getattr(sampler, "generator", None))
            loader.__dict__["_replayable"] = wrapped  # DataLoader's __setattr__ guards its own fields only
        return wrapped

    def state(self) -> torch.Tensor | None:
        return None if self.generator is None else self.generator.get_state()

    def __len__(self) -> int:
        return len(self.base)

    def __iter__(self) -> Iterator[Any]:
        # Runs at the epoch's first batch (after Lightning's set_epoch), before the sampler draws its order.
        if self.generator is not None and self.replay_state is not None:
            self.generator.set_state(self.replay_state)
        self.start_state = self.state()
        skip, self.skip, self.replay_state = self.skip, 0, None
        for n, indices in enumerate(self.base):
            if n >= skip:
                yield indices
