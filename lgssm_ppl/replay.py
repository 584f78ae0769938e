"""Former home of ``lgssm replay``, kept so that old imports work: :mod:`lgssm_ppl.evaluation.replay`."""
from lgssm_ppl.checkpoint import file_sha256
from lgssm_ppl.evaluation.control import tracking_cost_from_log
from lgssm_ppl.evaluation.replay import corruption_kinds, replay, replay_episode, write_replay_section

__all__ = ["replay_episode", "replay", "write_replay_section", "corruption_kinds", "tracking_cost_from_log",
           "file_sha256"]
