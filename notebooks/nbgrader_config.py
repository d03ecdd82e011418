"""nbgrader course configuration: this folder is the course root, `offrl` the assignment.

    make notebooks-release    nbgrader generate_assignment offrl  -> release/offrl/ (no solutions)
    nbgrader collect / autograde offrl --student <id>             (run from this folder)

nbgrader runs no student code here: `autograde` restores the read-only cells, clears the outputs and records
the written answers for grading by hand, without executing the notebook (no preprocessor of it runs a
kernel), so no notebook can read the course's files, write the gradebook or the instructor's environment.
The exercise functions are graded by the autograder, sandboxed, from the submitted notebooks
(`autograder/notebooks.py`, part 6 of course.toml); no cell here carries automatic points.
"""

import os

from nbgrader.converters.autograde import Autograde
from nbgrader.preprocessors import Execute

c = get_config()  # noqa: F821 - provided by nbgrader
here = os.path.dirname(os.path.abspath(__file__))
c.CourseDirectory.root = here
c.CourseDirectory.course_id = "offrl"
c.CourseDirectory.db_url = "sqlite:///" + os.path.join(here, "gradebook.db")
c.CourseDirectory.ignore = [".ipynb_checkpoints", "*.pyc", "__pycache__", "runs", "figures", "feedback"]
c.ClearSolutions.code_stub = {"python": "# YOUR CODE HERE\nraise NotImplementedError()"}
c.ClearSolutions.text_stub = "YOUR ANSWER HERE"
c.Autograde.autograde_preprocessors = [p for p in Autograde.class_traits()["autograde_preprocessors"].default()
                                       if p is not Execute]
