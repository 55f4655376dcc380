"""Test-session set-up shared by the unit tests and the notebooks.

nbmake starts each notebook in a kernel that inherits this process's environment, so setting
``CARET_SMOKE`` here puts every notebook in smoke mode without flags on the command line.
"""

import os

os.environ["CARET_SMOKE"] = "1"
