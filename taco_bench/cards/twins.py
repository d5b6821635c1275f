"""Stages that are one stage: the MTRL protocol whose training stage is a transfer's
source stage.

The MTRL stage of ``mtrl-mt10`` and the source stage of ``transfer-mt10`` train the
same method card on the same task set with the same values, and a seed's stage draws
its seeds from the seed alone (``cards/seeding.py``): the two are one computation.
So a transfer takes that MTRL run as its source (running it as the MTRL protocol's own
run when it is missing), and a sweep plans one node for both. Only without ``--set``:
a command line's overrides are stated for one protocol, not for its twin.
"""

from __future__ import annotations

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import Overrides
from taco_bench.cards.plan import plan_budget
from taco_bench.cards.protocols import ProtocolCard, load_protocol, protocol_names


def mtrl_twin(transfer: ProtocolCard, source_set: str, budget: str, method_card: MethodCard,
              overrides: Overrides) -> ProtocolCard | None:
    """The MTRL protocol whose ``budget`` trains ``method_card`` on ``source_set`` exactly
    as ``transfer``'s source stage does, or None (none does, or overrides are given)."""
    if overrides or transfer.kind != "transfer":
        return None
    source = plan_budget(transfer, budget, method_card).source
    for name in protocol_names():
        twin = load_protocol(name)
        if twin.kind != "mtrl" or twin.task_set != source_set:
            continue
        if plan_budget(twin, budget, method_card).train.same_computation(source):
            return twin
    return None
