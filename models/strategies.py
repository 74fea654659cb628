"""The strategy names, spelled once: each set below is built from the ones before it.

- pipelined (Arb.V, Fixed.V): the Lyapunov controller with the pipeline of Fig. 6;
- controlled: those plus Seq.V, every strategy the Controller runs (controller.py);
- fixed schedules (Sec. 6.6, fixed_schedule.py): "baseline" and "traditional", no controller and no DD;
- not pipelined: Seq.V and "traditional", whose next window waits for this window's tasks;
- session: what the session flow offers (no Seq.V: the flow profiles once);
- flow: what `flows.control.make_controller` builds (controlled + fixed schedules);
- replay: the flow's strategies plus the hindsight "oracle" (replay.py).

The sets are `Literal` types (nested Literals flatten), so Prefect and pydantic validate a flow parameter
typed with one, and the tuples are their values in the order the reports list them. The session
strategies, which the command line offers, are also a str-valued Enum built from their tuple
(`SessionStrategyChoice`; `choices` builds one), so typer lists and validates them.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TYPE_CHECKING, Literal, cast, get_args

PipelinedStrategy = Literal["arbitrary", "fixed"]
SequentialStrategy = Literal["sequential"]
TraditionalStrategy = Literal["traditional"]
ControlledStrategy = Literal[PipelinedStrategy, SequentialStrategy]
FixedScheduleStrategy = Literal["baseline", TraditionalStrategy]
# No pipeline of Fig. 6: the DD of the next window waits for this window's tasks.
NotPipelinedStrategy = Literal[SequentialStrategy, TraditionalStrategy]
SessionStrategy = Literal[PipelinedStrategy, FixedScheduleStrategy]
FlowStrategy = Literal[ControlledStrategy, FixedScheduleStrategy]
ReplayStrategy = Literal[FlowStrategy, "oracle"]

PIPELINED: tuple[str, ...] = get_args(PipelinedStrategy)
CONTROLLED: tuple[str, ...] = get_args(ControlledStrategy)
FIXED_SCHEDULES: tuple[str, ...] = get_args(FixedScheduleStrategy)
SESSION_STRATEGIES: tuple[str, ...] = get_args(SessionStrategy)
FLOW_STRATEGIES: tuple[str, ...] = get_args(FlowStrategy)
REPLAY_STRATEGIES: tuple[str, ...] = get_args(ReplayStrategy)
NOT_PIPELINED: tuple[str, ...] = get_args(NotPipelinedStrategy)


def choices(name: str, values: tuple[str, ...], module: str = __name__) -> type[StrEnum]:
    """A str-valued Enum named ``name`` whose members are ``values`` (member name = value), for a command
    line that lists and validates a choice (typer) from the one tuple that spells it. ``module``: where
    the Enum is bound to ``name`` (so that it pickles)."""
    if not values or len(set(values)) != len(values):
        raise ValueError(f"{values=} but expected distinct names")
    return cast("type[StrEnum]", StrEnum(name, {v: v for v in values}, module=module))


# The session strategies as an Enum (typer's choices). For a type checker a StrEnum class of its own (a
# class, not an alias of StrEnum, so that `SessionStrategyChoice["arbitrary"]` reads as a member lookup):
# its members come from the tuple at run time.
if TYPE_CHECKING:

    class SessionStrategyChoice(StrEnum): ...

else:
    SessionStrategyChoice = choices("SessionStrategyChoice", SESSION_STRATEGIES)
