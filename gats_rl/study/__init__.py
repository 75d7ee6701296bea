"""The paper's Goldfish study (``gats-rl goldfish``): everything it alone uses, in one place.

* :mod:`agents`: an agent is a name and the keys of ``gats-rl gats`` (``planner.depth``,
  ``planner.type``, ``planner.uct.*``, ``dyna.enabled``), or a shorthand of them;
* :mod:`engines`: the two engines that compute the same run (``table``, ``tree``);
* :mod:`runner`: the split over worker processes and the study's files;
* :mod:`report`: the table, figures and statistics;
* :mod:`ensemble`, :mod:`ensemble_dqn`, :mod:`replay`: the seeds' Q networks as one
  stacked ensemble, its batched DQN and its per-member memories;
* :mod:`tabular`, :mod:`tabular_uct`: the full tree and UCT by table on an enumerable model.
"""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.study.agents import StudyAgent, agent_settings, parse_agents
from gats_rl.study.engines import ENGINES, run_agent, run_agents
from gats_rl.study.report import load_results, report_study
from gats_rl.study.runner import run_study, split_agents

__all__ = ["ENGINES", "StudyAgent", "agent_settings", "load_results", "parse_agents", "report_study", "run_agent",
           "run_agents", "run_study", "split_agents"]
