"""The observation layout as plain data.

An observation row is one or two *graph parts* laid end to end. A graph part is

``[ego block | slot 0 | slot 1 | ... | slot S-1]``

- the ego block is the seed's ``X_i = (x, y, vx, vy)`` (absolute position and velocity);
- each slot describes one other node (another agent, the prey, a pool, an obstacle):

  ====================  ====  ==================================================
  field                 size  meaning
  ====================  ====  ==================================================
  ``present``           1     1 if the node is observed, else 0 (and the slot is 0)
  ``type``              T     one-hot over :data:`NODE_TYPES`
  ``rel_pos``           2     ``x_j - x_i`` (equivariant vector)
  ``vel``               2     ``v_j`` (equivariant vector)
  ``dist``              1     ``d_ij = ||x_j - x_i||`` (invariant)
  ``cos``               1     ``cos theta_ij`` from the ego's heading (invariant)
  ``sin``               1     ``sin theta_ij`` (a pseudo-scalar: flips sign under reflections)
  ``extra``             E     task-specific invariant scalars (e.g. ``nearest_pool``)
  ====================  ====  ==================================================

The actor part holds only what the ego agent observes (nodes outside its visual range have
``present = 0``). The critic part, added by :class:`sb3_hepn.CentralisedCriticWrapper`,
holds the global state in the same format, with the ego first and every node present.

Layouts are frozen dataclasses of ints and strings: they pickle, compare by value and can
be passed in ``policy_kwargs``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

NODE_TYPES: tuple[str, ...] = ("agent", "prey", "pool", "obstacle")
EGO_FIELDS: tuple[str, ...] = ("x", "y", "vx", "vy")
EGO_DIM = len(EGO_FIELDS)

#: Fixed slot fields before the task's extras: (name, size).
_SLOT_FIELDS: tuple[tuple[str, int], ...] = (
    ("present", 1),
    ("type", len(NODE_TYPES)),
    ("rel_pos", 2),
    ("vel", 2),
    ("dist", 1),
    ("cos", 1),
    ("sin", 1),
)


def _field_offsets(n_extra: int) -> dict[str, slice]:
    offsets: dict[str, slice] = {}
    start = 0
    for name, size in (*_SLOT_FIELDS, ("extra", n_extra)):
        offsets[name] = slice(start, start + size)
        start += size
    return offsets


@dataclass(frozen=True)
class GraphLayout:
    """One graph part of an observation row: the ego block followed by fixed-size slots.

    :param slot_types: node type of every slot, each one of :data:`NODE_TYPES`
    :param extra_names: names of the task-specific invariant scalars at the end of each slot
    """

    slot_types: tuple[str, ...]
    extra_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        object.__setattr__(self, "slot_types", tuple(self.slot_types))
        object.__setattr__(self, "extra_names", tuple(self.extra_names))
        unknown = sorted(set(self.slot_types) - set(NODE_TYPES))
        if unknown:
            raise ValueError(f"slot_types: unknown node types {unknown}; expected {NODE_TYPES}")

    @property
    def n_slots(self) -> int:
        return len(self.slot_types)

    @property
    def n_extra(self) -> int:
        return len(self.extra_names)

    @property
    def slot_dim(self) -> int:
        return sum(size for _, size in _SLOT_FIELDS) + self.n_extra

    @property
    def size(self) -> int:
        """Length of this part in an observation row."""
        return EGO_DIM + self.n_slots * self.slot_dim

    def offsets(self) -> dict[str, slice]:
        """Slices of each named field inside one slot."""
        return _field_offsets(self.n_extra)

    def split(self, part):
        """Split ``(..., size)`` rows (numpy or torch) into ego ``(..., 4)`` and slots ``(..., S, slot_dim)``."""
        if part.shape[-1] != self.size:
            raise ValueError(f"expected rows of length {self.size}, got {part.shape[-1]}")
        ego = part[..., :EGO_DIM]
        slots = part[..., EGO_DIM:].reshape(*part.shape[:-1], self.n_slots, self.slot_dim)
        return ego, slots


@dataclass(frozen=True)
class ObservationLayout:
    """Where the actor's local graph and the critic's global graph sit in an observation row.

    :param actor: the local part (what the ego agent observes)
    :param critic: the agent-specific global state, or ``None`` for a local-only observation
    :param declared: the outside env's own observation layout that these rows were made from
        (:class:`DeclaredLayout`), or ``None`` for this project's tasks; saved with a model
    """

    actor: GraphLayout
    critic: GraphLayout | None = None
    declared: DeclaredLayout | None = None

    @property
    def actor_slice(self) -> slice:
        return slice(0, self.actor.size)

    @property
    def critic_slice(self) -> slice:
        if self.critic is None:
            raise ValueError("this layout has no critic part; wrap the env in CentralisedCriticWrapper")
        return slice(self.actor.size, self.actor.size + self.critic.size)

    @property
    def size(self) -> int:
        return self.actor.size + (0 if self.critic is None else self.critic.size)


# ---------------------------------------------------------------------- declared layouts
#: how a slot without a presence column tells that it is empty (:class:`DeclaredLayout`)
ABSENCE_RULES: tuple[str, ...] = ("never", "zero")


def _columns(where: str, value, count: int) -> tuple[int, ...]:
    """``value`` as a tuple of ``count`` column indices, or a one-line ``ValueError`` naming ``where``."""
    if count > 1 and isinstance(value, (int, float, str)):
        raise ValueError(f"{where}: a vector needs {count} columns, got the scalar {value!r}")
    if count == 1 and not isinstance(value, (tuple, list)):
        value = (value,)
    if not isinstance(value, (tuple, list)) or len(value) != count:
        raise ValueError(f"{where}: expected {count} column indices, got {value!r}")
    for column in value:
        if isinstance(column, bool) or not isinstance(column, int):
            raise ValueError(f"{where}: column indices are integers, got {column!r}")
    if len(set(value)) != len(value):
        raise ValueError(f"{where}: the columns {tuple(value)} repeat")
    return tuple(value)


@dataclass(frozen=True)
class Slot:
    """One other body in every observation row of a :class:`DeclaredLayout` (column indices).

    :param node_type: the body's node type, one of :data:`NODE_TYPES`
    :param rel_pos: the two columns of ``x_j - x_i``, its position relative to the observer
    :param rel_vel: the two columns of ``v_j - v_i``, or ``None`` (not observed: the node's
        velocity channel is 0)
    :param present: the column that is 1 when the body is observed and 0 when not, or ``None``
        (see :attr:`DeclaredLayout.absent_when`)
    :param scalars: ``(name, column)`` pairs of invariant scalars of the body (a distance, a
        charge, a team id; never a coordinate or an angle, which would break the symmetry)
    """

    node_type: str
    rel_pos: tuple[int, int]
    rel_vel: tuple[int, int] | None = None
    present: int | None = None
    scalars: tuple[tuple[str, int], ...] = ()


@dataclass(frozen=True)
class DeclaredLayout:
    """What the columns of an outside env's observation row are, so that a graph policy can read it.

    Plain data (frozen, picklable, compared by value). :class:`envs.declared.DeclaredEnv` turns
    each row into the row format of :class:`GraphLayout`, which every policy reads.

    :param obs_dim: the length of a row (every agent's observation has this one shape)
    :param slots: the other bodies a row describes (:class:`Slot`), the other agents first (as in this
        project's tasks; GCS's policy needs it), then the rest
    :param position: the two columns of the observer's absolute position, or ``None``. Graph
        policies never read it (their graphs are relative to the observer, so translation-invariant);
        the centralised critic needs it to place the other agents
    :param velocity: the two columns of the observer's own velocity, or ``None``
    :param absent_when: for slots without a ``present`` column: ``"never"`` (always observed)
        or ``"zero"`` (a slot whose columns are all exactly 0 is empty: zero padding)
    """

    obs_dim: int
    slots: tuple[Slot, ...]
    position: tuple[int, int] | None = None
    velocity: tuple[int, int] | None = None
    absent_when: str = "never"

    def __post_init__(self) -> None:
        if isinstance(self.obs_dim, bool) or not isinstance(self.obs_dim, int) or self.obs_dim < 1:
            raise ValueError(f"obs_dim: expected a positive integer, got {self.obs_dim!r}")
        if self.absent_when not in ABSENCE_RULES:
            raise ValueError(f"absent_when: expected one of {ABSENCE_RULES}, got {self.absent_when!r}")
        if not isinstance(self.slots, (tuple, list)) or not self.slots:
            raise ValueError(f"slots: expected a non-empty sequence of Slot, got {self.slots!r}")
        owner: dict[int, str] = {}

        def claim(where: str, value, count: int) -> tuple[int, ...]:
            columns = _columns(where, value, count)
            for column in columns:
                if not 0 <= column < self.obs_dim:
                    raise ValueError(f"{where}: column {column} is outside the row of {self.obs_dim} columns")
                if column in owner:
                    raise ValueError(f"{where}: column {column} is also {owner[column]}")
                owner[column] = where
            return columns

        for name in ("position", "velocity"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, claim(name, value, 2))
        slots = []
        for k, slot in enumerate(self.slots):
            where = f"slots[{k}]"
            if not isinstance(slot, Slot):
                raise ValueError(f"{where}: expected a Slot, got {type(slot).__name__}")
            if slot.node_type not in NODE_TYPES:
                raise ValueError(f"{where}.node_type: expected one of {NODE_TYPES}, got {slot.node_type!r}")
            rel_pos = claim(f"{where}.rel_pos", slot.rel_pos, 2)
            rel_vel = None if slot.rel_vel is None else claim(f"{where}.rel_vel", slot.rel_vel, 2)
            present = None if slot.present is None else claim(f"{where}.present", slot.present, 1)[0]
            if not isinstance(slot.scalars, (tuple, list)):
                raise ValueError(f"{where}.scalars: expected (name, column) pairs, got {slot.scalars!r}")
            scalars = []
            for j, pair in enumerate(slot.scalars):
                if not isinstance(pair, (tuple, list)) or len(pair) != 2 or not isinstance(pair[0], str):
                    raise ValueError(f"{where}.scalars[{j}]: expected a (name, column) pair, got {pair!r}")
                scalars.append((pair[0], claim(f"{where}.scalars[{j}] ({pair[0]})", pair[1], 1)[0]))
            names = [name for name, _ in scalars]
            if len(set(names)) != len(names):
                raise ValueError(f"{where}.scalars: the names {names} repeat")
            slots.append(Slot(slot.node_type, rel_pos, rel_vel, present, tuple(scalars)))
        object.__setattr__(self, "slots", tuple(slots))

    @property
    def scalar_names(self) -> tuple[str, ...]:
        """The names of every slot's scalars, in order of first appearance (the rows' ``extra``)."""
        return tuple(dict.fromkeys(name for slot in self.slots for name, _ in slot.scalars))

    def graph_layout(self) -> GraphLayout:
        """The :class:`GraphLayout` of the rows :class:`envs.declared.DeclaredEnv` makes of these."""
        return GraphLayout(tuple(slot.node_type for slot in self.slots), self.scalar_names)
