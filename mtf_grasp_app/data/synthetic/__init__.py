"""The built-in synthetic grasp dataset (a package; the split into its modules follows)."""

from mtf_grasp_app.data.synthetic.objects import *  # noqa: F401,F403
from mtf_grasp_app.data.synthetic.objects import __all__  # noqa: F401
