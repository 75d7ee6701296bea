"""Per-member replay memories for an ensemble trained as one batch."""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["EnsembleReplay", "IndexedEnsembleReplay", "NotebookReplay"]


class EnsembleReplay:
    """``K`` ring buffers in one set of tensors ``[K, capacity, ...]``.

    ``add(member, data)`` appends rows to their members' rings (any number per
    member, vectorised); ``sample(batch)`` draws ``[K, batch]`` with independent
    uniform indices per member. Hand-written because TorchRL's buffers sample over the
    whole storage, and the study needs ``K`` independent memories sampled in one gather.
    """

    def __init__(self, num_members: int, capacity: int, example: TensorDict, generator: torch.Generator):
        self.K, self.capacity, self.generator = num_members, capacity, generator
        self.data = example[:1].expand(num_members, capacity).clone().zero_()
        self.ptr = torch.zeros(num_members, dtype=torch.long)
        self.size = torch.zeros(num_members, dtype=torch.long)

    def add(self, member: torch.Tensor, rows: TensorDict) -> None:
        member = member.reshape(-1)
        if member.numel() == 0:
            return
        order = torch.argsort(member, stable=True)
        member, rows = member[order], rows[order]
        counts = torch.bincount(member, minlength=self.K)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(member.numel()) - starts[member]
        slot = (self.ptr[member] + rank) % self.capacity
        self.data[member, slot] = rows
        self.ptr = (self.ptr + counts) % self.capacity
        self.size = torch.clamp(self.size + counts, max=self.capacity)

    def sample(self, batch: int) -> TensorDict:
        u = torch.rand(self.K, batch, generator=self.generator)
        idx = (u * self.size.unsqueeze(-1)).long()
        return self.data[torch.arange(self.K).unsqueeze(-1), idx]


class IndexedEnsembleReplay:
    """Per-member replay memories of an enumerated model's transitions, stored compactly:
    a transition is one index ``state * A + action`` (2 bytes), its next state, reward
    and termination read from the model's tables (``next_flat``, ``reward_flat``,
    ``term_flat``, each ``[S * A]``) and its observations from the state table when a
    batch is drawn: the model is deterministic, so the pair is the whole transition. Each
    member owns a region of one flat tensor, of its own capacity, so members that store
    more (Dyna-Q's generated transitions) do not make the others' memories larger.

    A full region is overwritten oldest first (a ring); a capacity of at least every
    transition a member will see keeps everything, as the authors' Goldfish notebook does.
    ``sample(batch)`` draws ``[K, batch]`` uniformly over each member's stored rows with
    one ``torch.rand(K, batch)`` from ``generator``. Plain tensors, not TensorDicts: at one
    transition per member per step their indexing overhead is most of the cost.
    """

    def __init__(self, capacities, tables, num_actions: int, generator: torch.Generator):
        cap = torch.as_tensor(capacities, dtype=torch.long).reshape(-1)
        if int(cap.min()) < 1:
            raise ValueError(f"every member needs a capacity >= 1, got {cap.tolist()}")
        self.next_flat, self.reward_flat, self.term_flat = tables
        self.num_actions = int(num_actions)
        self.K, self.capacity, self.generator = cap.numel(), cap, generator
        self.offset = torch.cumsum(cap, 0) - cap
        num_pairs = self.next_flat.numel()
        self.flat = torch.zeros(int(cap.sum()), dtype=torch.int16 if num_pairs < 2**15 else torch.int32)
        self.ptr = torch.zeros(self.K, dtype=torch.long)
        self.size = torch.zeros(self.K, dtype=torch.long)

    @property
    def nbytes(self) -> int:
        return self.flat.numel() * self.flat.element_size()

    def add_each(self, flat) -> None:
        """One transition per member, member ``k``'s at row ``k`` of ``flat`` ``[K]``."""
        self.flat[self.offset + self.ptr] = flat.to(self.flat.dtype)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = torch.clamp(self.size + 1, max=self.capacity)

    def add(self, member, flat) -> None:
        """Any number of transitions, row ``i`` to member ``member[i]``."""
        member = member.reshape(-1)
        if member.numel() == 0:
            return
        order = torch.argsort(member, stable=True)
        self.add_grouped(member[order], flat.reshape(-1)[order])

    def add_grouped(self, member, flat) -> None:
        """:meth:`add` for rows already grouped by member in ascending order (what
        :func:`~gats_rl.study.tabular.draw_leaf_edges` returns): no sort."""
        if member.numel() == 0:
            return
        counts = torch.bincount(member, minlength=self.K)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(member.numel()) - starts[member]
        slot = self.offset[member] + (self.ptr[member] + rank) % self.capacity[member]
        self.flat[slot] = flat.to(self.flat.dtype)
        self.ptr = (self.ptr + counts) % self.capacity
        self.size = torch.minimum(self.size + counts, self.capacity)

    def add_blocks(self, member, flat) -> None:
        """``flat[i]`` (``[n, c]``) to member ``member[i]`` (distinct members): ``c`` rows each,
        as ``c`` writes in order would leave them."""
        c = flat.shape[1]
        m = member.unsqueeze(-1)
        rank = torch.arange(c)
        slot = self.offset[m] + (self.ptr[m] + rank) % self.capacity[m]
        if c > int(self.capacity[member].min()):
            # More rows than a ring holds: only the last `capacity` land (one index_put_ with
            # repeated slots leaves which write wins undefined).
            keep = rank >= c - self.capacity[m]
            self.flat[slot[keep]] = flat[keep].to(self.flat.dtype)
        else:
            self.flat[slot] = flat.to(self.flat.dtype)
        self.ptr[member] = (self.ptr[member] + c) % self.capacity[member]
        self.size[member] = torch.minimum(self.size[member] + c, self.capacity[member])

    def state_dict(self) -> dict:
        """What is stored (each member's first ``size`` rows of its region: a region fills
        from its start and wraps only once full), with the pointers; a checkpoint early in a
        run is small."""
        idx = torch.cat([torch.arange(int(o), int(o) + int(n)) for o, n in zip(self.offset, self.size)])
        return {"capacity": self.capacity.clone(), "rows": self.flat[idx].clone(), "ptr": self.ptr.clone(),
                "size": self.size.clone()}

    def load_state_dict(self, state: dict) -> None:
        if not torch.equal(state["capacity"], self.capacity):
            raise ValueError(f"saved replay capacities {state['capacity'].tolist()} differ from "
                             f"{self.capacity.tolist()}")
        size = state["size"]
        if int(size.sum()) != state["rows"].numel() or bool((size > self.capacity).any()):
            raise ValueError("saved replay is inconsistent: its sizes do not match its rows")
        idx = torch.cat([torch.arange(int(o), int(o) + int(n)) for o, n in zip(self.offset, size)])
        self.flat.zero_()
        self.flat[idx] = state["rows"].to(self.flat.dtype)
        self.ptr, self.size = state["ptr"].clone(), size.clone()

    def rows(self, idx):
        """``(state, action, next_state, reward, terminated)`` of stored rows ``idx``."""
        f = self.flat[idx].long()
        return f // self.num_actions, f % self.num_actions, self.next_flat[f], self.reward_flat[f], self.term_flat[f]

    def sample(self, batch: int):
        """``(state, action, next_state, reward, terminated)``, each ``[K, batch]`` (rows and
        actions as int64)."""
        u = torch.rand(self.K, batch, generator=self.generator)
        return self.rows((u * self.size.unsqueeze(-1)).long() + self.offset.unsqueeze(-1))


class NotebookReplay:
    """The authors' notebook's replay memory, misalignment included, for ``K`` members.

    The notebook (``synthetic/Grid.ipynb``; ``../shared/notes/goldfish-notebook.md``) keeps
    three growing arrays: ``states`` starts with the start cell and gets the next state of
    every step, plus one more start-cell row at the start of every episode after the first;
    ``actions`` and ``rewards`` get one row per step. A sample ``j`` (uniform over the steps
    so far) is read as ``(states[j], actions[j], rewards[j], states[j + 1])``, with the
    bootstrap dropped where the step's reward is not the life cost alone. After ``k``
    episode starts the state rows are ``k`` ahead of the action rows, so only the first
    episode's tuples are true transitions.

    Here a step's row is its true ``(state, action)`` pair as one index ``state * A +
    action`` (the action, reward and termination are read from the model's tables, where
    the notebook stores the action and reward themselves), and ``states`` holds state rows.
    Termination stands in for the notebook's reward test: in the Goldfish grid a step
    terminates exactly where its reward is not the life cost alone.

    Dyna-Q's generated transitions (which the notebook does not have) are true tuples kept
    in an :class:`IndexedEnsembleReplay` of capacity ``generated``; a batch draws uniformly
    over a member's real and generated rows together. ``tables`` are the model's
    ``(next_flat, reward_flat, term_flat)``.
    """

    def __init__(self, steps: int, num_states: int, num_actions: int, start_row: int, generator: torch.Generator,
                 *, num_members: int, tables, generated=None):
        self.K, self.A, self.steps, self.generator = num_members, num_actions, int(steps), generator
        flat_dtype = torch.int16 if num_states * num_actions < 2**15 else torch.int32
        row_dtype = torch.int16 if num_states < 2**15 else torch.int32
        # At most one start row per step on top of one next state per step.
        self.state_cap = 2 * self.steps + 1
        self.states = torch.zeros(num_members, self.state_cap, dtype=row_dtype)
        self.states[:, 0] = start_row
        self.flat = torch.zeros(num_members, max(self.steps, 1), dtype=flat_dtype)
        self.start_row = int(start_row)
        self.num_rows = torch.ones(num_members, dtype=torch.long)  # state rows stored
        self.size = torch.zeros(num_members, dtype=torch.long)  # steps stored
        self.member = torch.arange(num_members)
        gen = torch.as_tensor(generated if generated is not None else [0] * num_members).reshape(-1)
        self.tables = tables
        self.generated = (IndexedEnsembleReplay(gen.clamp(min=1), tables, num_actions, generator)
                          if int(gen.max()) > 0 else None)

    @property
    def nbytes(self) -> int:
        extra = self.generated.nbytes if self.generated is not None else 0
        return self.states.numel() * self.states.element_size() + self.flat.numel() * self.flat.element_size() + extra

    def state_dict(self) -> dict:
        """What is stored so far (the filled columns of ``states`` and of the step rows), with
        the generated store's own."""
        rows, steps = int(self.num_rows.max()), int(self.size.max())
        return {"states": self.states[:, :rows].clone(), "steps": self.flat[:, :steps].clone(),
                "num_rows": self.num_rows.clone(), "size": self.size.clone(),
                "generated": None if self.generated is None else self.generated.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if (state["generated"] is None) != (self.generated is None):
            raise ValueError("saved replay and this one differ in holding generated transitions")
        rows, steps = state["states"].shape[1], state["steps"].shape[1]
        if state["states"].shape[0] != self.K or rows > self.state_cap or steps > self.flat.shape[1]:
            raise ValueError(f"saved replay of shape {tuple(state['states'].shape)} does not fit "
                             f"{self.K} members x {self.steps} steps")
        self.states.zero_()
        self.states[:, 0] = self.start_row
        self.states[:, :rows] = state["states"].to(self.states.dtype)
        self.flat.zero_()
        self.flat[:, :steps] = state["steps"].to(self.flat.dtype)
        self.num_rows, self.size = state["num_rows"].clone(), state["size"].clone()
        if self.generated is not None:
            self.generated.load_state_dict(state["generated"])

    def add_steps(self, state, action, next_state, episode_over) -> None:
        """One real step per member (``[K]`` each): its true state row and action, the row of
        the state it moved to, and whether its episode ended (a new one starts next)."""
        self.flat[self.member, self.size] = (state * self.A + action).to(self.flat.dtype)
        self.size += 1
        self.states[self.member, self.num_rows] = next_state.to(self.states.dtype)
        self.num_rows += 1
        # The notebook appends the start cell at the start of the next episode.
        over = episode_over.nonzero().squeeze(-1)
        if over.numel():
            self.states[over, self.num_rows[over]] = self.start_row
            self.num_rows[over] += 1

    def add_step_blocks(self, state, action, next_state, episode_over) -> None:
        """:meth:`add_steps` for ``T`` steps at once (each ``[K, T]``, step order along the
        last dim): the same rows at the same places, with one write per array."""
        T = state.shape[1]
        m = self.member.unsqueeze(-1)
        self.flat[m, self.size.unsqueeze(-1) + torch.arange(T)] = (state * self.A + action).to(self.flat.dtype)
        self.size += T
        rows = 1 + episode_over.long()  # the next state, and the start cell after an episode's end
        at = self.num_rows.unsqueeze(-1) + rows.cumsum(-1) - rows  # where each step's next state goes
        self.states[m, at] = next_state.to(self.states.dtype)
        over = episode_over.nonzero(as_tuple=True)
        self.states[over[0], at[over] + 1] = self.start_row
        self.num_rows += rows.sum(-1)

    def add_grouped(self, member, flat) -> None:
        """Generated transitions (Dyna-Q), row ``i`` to member ``member[i]``, grouped by member."""
        if member.numel():
            self.generated.add_grouped(member, flat)

    def add_blocks(self, member, flat) -> None:
        """Generated transitions (Dyna-Q), ``flat[i]`` (``[n, c]``) to member ``member[i]``."""
        self.generated.add_blocks(member, flat)

    def sample(self, batch: int):
        """``(state, action, next_state, reward, terminated)``, each ``[K, batch]``, read the
        notebook's way: row ``j`` of the actions with rows ``j`` and ``j + 1`` of the states."""
        total = self.size if self.generated is None else self.size + self.generated.size
        u = torch.rand(self.K, batch, generator=self.generator)
        j = (u * total.unsqueeze(-1)).long()
        m = self.member.unsqueeze(-1)
        real = j < self.size.unsqueeze(-1)
        jr = torch.minimum(j, (self.size - 1).clamp(min=0).unsqueeze(-1))
        f = self.flat[m, jr].long()
        state, next_state = self.states[m, jr].long(), self.states[m, jr + 1].long()
        _, reward_flat, term_flat = self.tables
        action, reward, term = f % self.A, reward_flat[f], term_flat[f]
        if self.generated is None:
            return state, action, next_state, reward, term
        g = (j - self.size.unsqueeze(-1)).clamp(min=0)
        gen = self.generated
        gi = torch.minimum(g, (gen.size - 1).clamp(min=0).unsqueeze(-1)) + gen.offset.unsqueeze(-1)
        return tuple(torch.where(real, a, b) for a, b in zip((state, action, next_state, reward, term), gen.rows(gi)))
