"""Learners of the FBI toolkit: Flow2Tactile and the one-step shortcut visuotactile policy.

Public API: :func:`fbi_learn.train.fit`, :func:`fbi_learn.evaluate.evaluate`,
:func:`fbi_learn.bench.bench`, :func:`fbi_learn.train.load_run`,
:func:`fbi_learn.generative.make_targets`, :class:`fbi_learn.config.RunConfig`.
"""

__version__ = "0.1.0"
