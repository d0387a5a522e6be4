"""One robot's behaviour state machine, written as a single table.

Every transition the robot can take is one row of :data:`TABLE`: the states it applies to,
the event, the next state and the actions the agent must carry out.  A pair that has no row
is ignored — the state stays and nothing happens — so a burst of random events can never
move the robot anywhere the table does not say.  The safety layer (:mod:`controller.robot.safety`)
turns sensor frames into the hazard events (``CLIFF``, ``BUMP`` …) that feed this table.

Two rows are special on purpose:

* ``ESTOP`` is reachable from every state and only ``RESET`` leaves it: an emergency stop
  beats every behaviour and holds until an operator clears it.
* ``PAUSED`` and ``STALE`` interrupt something; their way back (``RESUME`` / ``LINK_UP``)
  targets :data:`PREVIOUS`, the state that was interrupted, so a stalled link in the middle
  of a clean goes back to cleaning and one on the dock goes back to charging.  :data:`SAME`
  rows only trigger actions (a bump backs off and carries on).

A pause after a drop to Passive (``MODE_DROPPED``) ends by itself: the machine keeps time
(:meth:`RobotStateMachine.tick`, fed by the agent with each frame and whether Safe is
confirmed with the drop's cause gone) and resumes the task once that has held for
:attr:`DropRecovery.settle_s`, sending Safe again every :attr:`DropRecovery.retry_s` it has
not; each drop and each retry is a try, and past :attr:`DropRecovery.max_tries` the robot is
in FAULT, which an operator sees and clears with ``RESET``.  So such a pause never lasts
past :attr:`DropRecovery.bound_s`.  An operator's PAUSE holds until the operator ends it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from oi.packets import OIMode


class State(enum.Enum):
    CONNECTING = "connecting"  # link not up yet
    IDLE = "idle"
    SURVEY = "survey"
    CLEAN = "clean"
    DOCKING = "docking"
    CHARGING = "charging"
    PAUSED = "paused"
    STALE = "stale"  # the link went quiet; motors stopped until it recovers
    FAULT = "fault"  # cliff or wheel drop; needs an operator RESET
    ESTOP = "estop"


class Event(enum.Enum):
    LINK_UP = "link_up"
    LINK_STALE = "link_stale"
    MODE_DROPPED = "mode_dropped"  # packet 35 says Passive while we wanted Safe
    SURVEY = "survey"  # operator / coordinator commands
    CLEAN = "clean"
    DOCK = "dock"
    STOP = "stop"
    PAUSE = "pause"
    RESUME = "resume"
    RESET = "reset"
    ESTOP = "estop"
    SURVEY_DONE = "survey_done"  # behaviour reports
    CLEAN_DONE = "clean_done"
    DOCKED = "docked"  # charging source "home base" seen
    CHARGED = "charged"
    BUMP = "bump"  # safety layer
    CLIFF = "cliff"
    WHEEL_DROP = "wheel_drop"
    OVERCURRENT = "overcurrent"
    LOW_BATTERY = "low_battery"
    SAFE_RESTORED = "safe_restored"  # after a drop: Safe confirmed, its cause gone (tick)
    DROP_RETRY = "drop_retry"  # after a drop: still not back, send Safe again (tick)
    DROP_LIMIT = "drop_limit"  # a drop or retry past DropRecovery.max_tries


class Action(enum.Enum):
    DRIVE_ZERO = "drive_zero"  # Drive Direct 0 0, highest priority
    BRUSHES_OFF = "brushes_off"
    BACK_OFF = "back_off"  # reverse a short way after a bump
    ENTER_SAFE = "enter_safe"
    GO_PASSIVE = "go_passive"  # Start (128): the only mode in which the battery charges
    UNDOCK = "undock"  # reverse off the dock before driving a task
    BEGIN_SURVEY = "begin_survey"
    BEGIN_CLEAN = "begin_clean"
    RESUME_TASK = "resume_task"
    FINISH_CELL_THEN_DOCK = "finish_cell_then_dock"
    SEEK_DOCK = "seek_dock"
    REPORT = "report"  # tell the coordinator (fault, mode drop, task end)


#: Actions that make the wheels turn; none of them may come out of FAULT or ESTOP.
DRIVING_ACTIONS = frozenset(
    {
        Action.BACK_OFF,
        Action.UNDOCK,
        Action.BEGIN_SURVEY,
        Action.BEGIN_CLEAN,
        Action.RESUME_TASK,
        Action.SEEK_DOCK,
    }
)

#: States in which the motion layer may command non-zero wheel speeds.
DRIVING_STATES = frozenset({State.SURVEY, State.CLEAN, State.DOCKING})


class _Marker(enum.Enum):
    """Row targets that are not a fixed state."""

    PREVIOUS = "previous"  # the state this interruption interrupted
    SAME = "same"  # stay: the row only triggers actions


PREVIOUS = _Marker.PREVIOUS
SAME = _Marker.SAME
Target = State | _Marker

S = State
E = Event
A = Action
ANY: tuple[State, ...] = tuple(State)
ACTIVE = (S.SURVEY, S.CLEAN, S.DOCKING)
TASKS = (S.SURVEY, S.CLEAN)
HALT = (A.DRIVE_ZERO, A.BRUSHES_OFF)
LIVE = tuple(s for s in State if s is not S.ESTOP)  # ESTOP leaves only by RESET
NOT_STOPPED = tuple(s for s in LIVE if s is not S.FAULT)

# fmt: off
#: The whole behaviour: (from states, event, next state, actions).  Earlier rows win, so the
#: specific rows come before the catch-alls that share an event.
TABLE: tuple[tuple[tuple[State, ...], Event, Target, tuple[Action, ...]], ...] = (
    # --- emergency stop: from anywhere, held until reset --------------------------------
    (ANY,                      E.ESTOP,        S.ESTOP,    (*HALT, A.REPORT)),
    ((S.ESTOP,),               E.RESET,        S.IDLE,     (A.DRIVE_ZERO,)),
    # --- hazards: cliff and wheel drop stop everything ----------------------------------
    (NOT_STOPPED,              E.CLIFF,        S.FAULT,    (*HALT, A.REPORT)),
    (NOT_STOPPED,              E.WHEEL_DROP,   S.FAULT,    (*HALT, A.REPORT)),
    ((S.FAULT,),               E.RESET,        S.IDLE,     (A.DRIVE_ZERO,)),
    ((S.SURVEY, S.CLEAN),      E.BUMP,         SAME,       (A.DRIVE_ZERO, A.BACK_OFF)),
    (NOT_STOPPED,              E.OVERCURRENT,  SAME,       (A.BRUSHES_OFF, A.REPORT)),
    ((S.CLEAN,),               E.LOW_BATTERY,  SAME,       (A.FINISH_CELL_THEN_DOCK,)),
    ((S.IDLE, S.SURVEY, S.PAUSED), E.LOW_BATTERY, S.DOCKING, (*HALT, A.SEEK_DOCK)),
    # --- link -----------------------------------------------------------------------------
    ((S.CONNECTING,),          E.LINK_UP,      S.IDLE,     ()),
    ((S.STALE,),               E.LINK_UP,      PREVIOUS,   (A.RESUME_TASK,)),
    (NOT_STOPPED,              E.LINK_STALE,   S.STALE,    (*HALT, A.REPORT)),
    (TASKS,                    E.MODE_DROPPED, S.PAUSED,   (*HALT, A.ENTER_SAFE, A.REPORT)),
    # --- a pause after a mode drop (guarded: only that pause; see RobotStateMachine) ------
    ((S.PAUSED,),              E.MODE_DROPPED, SAME,       (*HALT, A.ENTER_SAFE)),
    ((S.PAUSED,),              E.SAFE_RESTORED, PREVIOUS,  (A.RESUME_TASK,)),
    ((S.PAUSED,),              E.DROP_RETRY,   SAME,       (A.ENTER_SAFE,)),
    ((*TASKS, S.PAUSED),       E.DROP_LIMIT,   S.FAULT,    (*HALT, A.REPORT)),
    # --- operator and coordinator commands --------------------------------------------
    ((S.IDLE,),                E.SURVEY,       S.SURVEY,   (A.ENTER_SAFE, A.BEGIN_SURVEY)),
    ((S.IDLE,),                E.CLEAN,        S.CLEAN,    (A.ENTER_SAFE, A.BEGIN_CLEAN)),
    ((S.CHARGING,),            E.SURVEY,       S.SURVEY,   (A.ENTER_SAFE, A.UNDOCK, A.BEGIN_SURVEY)),
    ((S.CHARGING,),            E.CLEAN,        S.CLEAN,    (A.ENTER_SAFE, A.UNDOCK, A.BEGIN_CLEAN)),
    ((S.IDLE, *TASKS, S.PAUSED), E.DOCK,       S.DOCKING,  (*HALT, A.SEEK_DOCK)),
    ((*ACTIVE, S.PAUSED),      E.STOP,         S.IDLE,     HALT),
    (TASKS,                    E.PAUSE,        S.PAUSED,   HALT),
    ((S.PAUSED,),              E.RESUME,       PREVIOUS,   (A.ENTER_SAFE, A.RESUME_TASK)),
    # --- behaviour reports -----------------------------------------------------------------
    ((S.SURVEY,),              E.SURVEY_DONE,  S.IDLE,     (*HALT, A.REPORT)),
    ((S.CLEAN,),               E.CLEAN_DONE,   S.IDLE,     (*HALT, A.REPORT)),
    ((S.DOCKING, S.IDLE),      E.DOCKED,       S.CHARGING, (A.GO_PASSIVE, A.REPORT)),
    ((S.CHARGING,),            E.CHARGED,      SAME,       (A.REPORT,)),
)
# fmt: on

#: States from which PREVIOUS is resolved: interruptions remember what they interrupted.
INTERRUPTIONS = frozenset({State.PAUSED, State.STALE})


@dataclass(frozen=True)
class Transition:
    source: State
    event: Event
    target: State
    actions: tuple[Action, ...]

    @property
    def changed(self) -> bool:
        return self.source is not self.target


def _index(
    rows: Iterable[tuple[tuple[State, ...], Event, Target, tuple[Action, ...]]],
) -> dict[tuple[State, Event], tuple[Target, tuple[Action, ...]]]:
    out: dict[tuple[State, Event], tuple[Target, tuple[Action, ...]]] = {}
    for sources, event, target, actions in rows:
        for s in sources:
            out.setdefault((s, event), (target, actions))
    return out


_INDEX = _index(TABLE)


def lookup(state: State, event: Event) -> tuple[Target, tuple[Action, ...]] | None:
    """The table's row for ``(state, event)``, or None when the table ignores the pair."""
    return _INDEX.get((state, event))


#: The mode packet 35 should report in each state; None = no expectation (do not fight it).
DESIRED_MODE: dict[State, OIMode | None] = {
    State.CONNECTING: None,
    State.IDLE: None,
    State.SURVEY: OIMode.SAFE,
    State.CLEAN: OIMode.SAFE,
    State.DOCKING: OIMode.PASSIVE,  # Seek Dock puts the OI in Passive itself
    State.CHARGING: OIMode.PASSIVE,  # the battery charges only in Passive
    State.PAUSED: None,
    State.STALE: None,
    State.FAULT: None,
    State.ESTOP: None,
}


@dataclass(frozen=True)
class DropRecovery:
    """How a pause after a drop to Passive ends without an operator."""

    settle_s: float = 0.5  # Safe confirmed and the cause gone this long: resume the task
    retry_s: float = 5.0  # not resumed this long: send Safe again, one more try
    max_tries: int = 3  # tries (drops and retries) in one episode before it is a FAULT
    clear_s: float = 10.0  # a resumed task this long without a drop ends the episode

    def __post_init__(self) -> None:
        for name, v, lo, hi in (
            ("settle_s", self.settle_s, 0.0, 60.0),
            ("retry_s", self.retry_s, 0.1, 600.0),
            ("clear_s", self.clear_s, 0.0, 3600.0),
        ):
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"drop recovery {name} must be in [{lo}, {hi}] s, got {v!r}")
        if not 1 <= self.max_tries <= 100:
            raise ValueError(f"drop recovery max_tries must be in 1..100, got {self.max_tries!r}")
        if self.settle_s >= self.retry_s:
            raise ValueError(
                f"drop recovery settle_s ({self.settle_s!r}) must be under retry_s "
                f"({self.retry_s!r}), or no try could ever succeed"
            )

    @property
    def bound_s(self) -> float:
        """The longest a pause after a drop lasts without a transition."""
        return self.max_tries * self.retry_s


#: Rows that apply only to a pause after a mode drop (an operator's pause ignores them).
_DROP_ONLY = frozenset({Event.SAFE_RESTORED, Event.DROP_RETRY, Event.MODE_DROPPED})


@dataclass
class RobotStateMachine:
    """The table plus the one piece of memory it needs: what interruptions interrupted.

    Interruptions nest (a pause, then the link stalls): ``resume`` is a stack, so each
    ``PREVIOUS`` goes back exactly one level.  Leaving an interruption any other way (stop,
    dock, fault, e-stop) forgets what it interrupted.
    """

    state: State = State.CONNECTING
    resume: list[State] = field(default_factory=list)
    history: list[Transition] = field(default_factory=list)
    history_limit: int = 256
    recovery: DropRecovery = field(default_factory=DropRecovery)
    #: Tries in the mode-drop episode in progress (0: none); see :class:`DropRecovery`.
    drop_tries: int = 0
    #: The current PAUSED (or the PAUSED a STALE interrupted) came from a mode drop.
    drop_paused: bool = False
    #: The time of the last :meth:`tick` (the agent's clock).
    now: float = 0.0
    _try_t: float = field(default=0.0, repr=False)  # when the current try began
    _ok_since: float | None = field(default=None, repr=False)
    _resumed_t: float | None = field(default=None, repr=False)

    def handle(self, event: Event) -> Transition:
        """Apply one event; returns the transition (unchanged state and no actions if ignored)."""
        guarded = self._guard(event)
        if guarded is None:
            return Transition(self.state, event, self.state, ())
        event = guarded
        row = lookup(self.state, event)
        if row is None:
            return Transition(self.state, event, self.state, ())
        target, actions = row
        if target is SAME:
            resolved = self.state
        elif target is PREVIOUS:
            resolved = self.resume.pop() if self.resume else State.IDLE
        else:
            assert isinstance(target, State)
            resolved = target
            if resolved in INTERRUPTIONS and resolved is not self.state:
                self.resume.append(self.state)
            elif resolved not in INTERRUPTIONS:
                self.resume.clear()
        if resolved not in DRIVING_STATES:
            # Resuming into a pause or onto the dock must not start the wheels: whatever a
            # row says, only a driving state may carry a driving action.
            actions = tuple(a for a in actions if a not in DRIVING_ACTIONS)
        t = Transition(self.state, event, resolved, actions)
        self.state = resolved
        self._after(t)
        self.history.append(t)
        if len(self.history) > self.history_limit:
            del self.history[: len(self.history) - self.history_limit]
        return t

    def tick(self, now: float, safe_ok: bool) -> Transition | None:
        """Time passes: resume, retry or give up a pause after a mode drop.

        ``safe_ok``: packet 35 confirms Safe and the drop's cause is gone (no cliff, wheel
        drop or bump, not on the charger).  Returns the transition taken, if any.
        """
        self.now = now
        r = self.recovery
        if self.state is State.PAUSED and self.drop_paused:
            if safe_ok:
                if self._ok_since is None:
                    self._ok_since = now
                if now - self._ok_since >= r.settle_s:
                    return self.handle(Event.SAFE_RESTORED)
            else:
                self._ok_since = None
            missed = math.floor((now - self._try_t) / r.retry_s)
            if missed >= 1:
                # Every retry period that went by is a try, even if no tick came in it:
                # the bound holds however the ticks fall.
                self._try_t += missed * r.retry_s
                self.drop_tries += missed
                self._ok_since = None
                if self.drop_tries > r.max_tries:
                    return self.handle(Event.DROP_LIMIT)
                return self.handle(Event.DROP_RETRY)
            return None
        if self.drop_tries and self.state in TASKS:
            if self._resumed_t is None:
                self._resumed_t = now
            elif now - self._resumed_t >= r.clear_s:
                self.drop_tries = 0  # the task ran on without a drop: the episode is over
                self._resumed_t = None
        return None

    def _guard(self, event: Event) -> Event | None:
        """The drop-recovery memory the table cannot hold: which rows apply, and when a drop
        has used up its tries (None: ignore the event)."""
        if event not in _DROP_ONLY:
            return event
        paused = self.state is State.PAUSED
        if paused and not self.drop_paused:
            return None  # an operator's pause: drops and ticks do not end it
        if event is Event.MODE_DROPPED and (paused or self.state in TASKS):
            self.drop_tries += 1
            self._ok_since = None
            if self.drop_tries > self.recovery.max_tries:
                return Event.DROP_LIMIT
        return event

    def _after(self, t: Transition) -> None:
        if t.target is State.PAUSED:
            if t.event is Event.MODE_DROPPED and t.source is not State.PAUSED:
                self.drop_paused = True
            if t.source is not State.PAUSED:
                self._try_t, self._ok_since = self.now, None  # a new stay: its own clock
        elif t.target is not State.STALE:
            self.drop_paused = False
            self._resumed_t = None
            if t.target not in TASKS:
                self.drop_tries = 0  # the task is over (or stopped): so is the episode

    @property
    def may_drive(self) -> bool:
        return self.state in DRIVING_STATES

    @property
    def desired_mode(self) -> OIMode | None:
        return DESIRED_MODE[self.state]
