"""``sdfbake.data``: the dataset reader, :mod:`sdfbake.pipeline.data` under its public name
(the module itself, not a copy: ``sdfbake.data is sdfbake.pipeline.data``)."""

import sys

from sdfbake.pipeline import data as _data

sys.modules[__name__] = _data
