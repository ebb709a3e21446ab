"""Planning scenarios: TOML files shipped with lpjax, and their loader."""

from .loader import ScenarioError as ScenarioError
from .loader import builtin_names as builtin_names
from .loader import check_start_goal as check_start_goal
from .loader import load_scenario as load_scenario
from .loader import parse_scenario as parse_scenario
from .model import Scenario as Scenario
