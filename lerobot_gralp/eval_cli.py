"""``gralp-eval``: ``lerobot-eval`` plus the D4RL-normalized score for ``--env.type=adroit|kitchen``.

It takes exactly ``lerobot-eval``'s flags, parses them with LeRobot's own parser into LeRobot's
``EvalPipelineConfig``, runs LeRobot's ``eval_main`` unchanged (so ``eval_info.json`` and the videos are
LeRobot's), then writes ``d4rl_score.json`` beside ``eval_info.json``
(:func:`lerobot_gralp.envs.scores.write_score_file`) and prints the normalized score. For other env
types it is plain ``lerobot-eval``. Example::

    gralp-eval --policy.path=CKPT --env.type=adroit --env.task=pen --eval.n_episodes=25 \\
        --eval.batch_size=5 --seed=0 --output_dir=outputs/eval/pen
"""

# No ``from __future__ import annotations``: LeRobot's ``parser.wrap`` reads the config class from the
# function's annotation object.
import logging

from lerobot.configs import parser
from lerobot.configs.eval import EvalPipelineConfig

from .envs.scores import SCORE_FILE, d4rl_env_of, summary_line, write_score_file

D4RL_ENV_TYPES = ("adroit", "kitchen")


@parser.wrap()
def gralp_eval(cfg: EvalPipelineConfig):
    from lerobot.scripts.lerobot_eval import eval_main

    eval_main(cfg)
    if cfg.env is None or cfg.env.type not in D4RL_ENV_TYPES:
        return None
    summary = write_score_file(cfg.output_dir, d4rl_env_of(cfg.env.type, cfg.env.task))
    logging.info("wrote %s", f"{cfg.output_dir}/{SCORE_FILE}")
    print(summary_line(summary))
    print(f"D4RL score: {cfg.output_dir}/{SCORE_FILE}")
    return summary


def main() -> None:
    from lerobot.utils.import_utils import register_third_party_plugins
    from lerobot.utils.utils import init_logging

    init_logging()
    register_third_party_plugins()
    gralp_eval()


if __name__ == "__main__":
    main()
