"""nbgrader course configuration: this folder is the course root, `offrl` the assignment.

    make notebooks-release    nbgrader generate_assignment offrl  -> release/offrl/ (no solutions, no hidden tests)
    nbgrader collect / autograde offrl --student <id>             (run from this folder)
"""

import os

from nbconvert.preprocessors import CoalesceStreamsPreprocessor
from nbgrader.converters.autograde import Autograde
from nbgrader.preprocessors import Execute

c = get_config()  # noqa: F821 - provided by nbgrader
here = os.path.dirname(os.path.abspath(__file__))
c.CourseDirectory.root = here
c.CourseDirectory.course_id = "offrl"
c.CourseDirectory.db_url = "sqlite:///" + os.path.join(here, "gradebook.db")
c.CourseDirectory.ignore = [".ipynb_checkpoints", "*.pyc", "__pycache__", "runs", "figures", "feedback"]
c.Execute.timeout = 3600  # the full-mode training cells take minutes
c.ClearSolutions.code_stub = {"python": "# YOUR CODE HERE\nraise NotImplementedError()"}
c.ClearSolutions.text_stub = "YOUR ANSWER HERE"
# after a notebook runs, each cell's stream outputs are merged and a progress bar keeps its last state, so
# the autograded notebook and its feedback show one line per bar, not every refresh
autograde = list(Autograde.class_traits()["autograde_preprocessors"].default())
autograde.insert(autograde.index(Execute) + 1, CoalesceStreamsPreprocessor)
c.Autograde.autograde_preprocessors = autograde
c.CoalesceStreamsPreprocessor.enabled = True
