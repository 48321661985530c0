"""Register an objective of your own and finetune with it, or with PPO, through the library's entry point.

    python examples/custom_objective.py PLANNER_DIR DATASET_DIR OUT_DIR [objective] [iterations]

``objective``: ``sl-half`` (registered below: the supervised eps-MSE at half weight) or any built-in
(``grpo``, ``ppo``, ``dpo``, ``sl``).
"""

import sys

from trajhf_rl import Objective, ObjectiveContext, finetune, make_objective, register_objective


class HalfLoss:
    """Wraps a loss module and halves its ``loss_*`` terms."""

    def __init__(self, inner):
        self.inner = inner

    def __call__(self, batch):
        out = self.inner(batch)
        for k in [k for k in out.keys() if k.startswith("loss_")]:
            out.set(k, 0.5 * out.get(k))
        return out


def build(ctx: ObjectiveContext) -> Objective:
    sl = make_objective("sl", ctx)  # reuse the built-in supervised objective's data and parameters
    return Objective("sl-half", HalfLoss(sl.loss), False, sl.params, data=sl.data, generator=sl.generator)


register_objective("sl-half", build, online=False, doc="supervised eps-MSE at half weight")

planner, data, out = sys.argv[1:4]
objective = sys.argv[4] if len(sys.argv) > 4 else "sl-half"
steps = int(sys.argv[5]) if len(sys.argv) > 5 else 2
summary = finetune(
    {
        "pretrained": planner,
        "data": data,
        "out": out,
        "objective": objective,
        "online": {"iterations": steps, "num_scenes": 2, "group_size": 4},
        "offline": {"steps": steps, "batch_size": 4},
        "refresh": {"steps": 0},
        "eval": {"every": steps, "k": 2, "max_scenes": 4, "test_max_scenes": 4},
        "threads": 1,
        "progress": False,
    }
)
print(
    f"{summary['objective']}: {summary['iterations']} iterations, test min_ade "
    f"{summary['before']['test/min_ade']:.3f} -> {summary['after']['test/min_ade']:.3f}"
)
