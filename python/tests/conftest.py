import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
# The package from the checkout, whether or not it is pip-installed.
sys.path.insert(0, os.path.dirname(HERE))
