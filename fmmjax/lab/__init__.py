"""The laboratory: experiments built on the library, each with its report.

- :mod:`fmmjax.lab.pairs`, :mod:`fmmjax.lab.pair_report`: the paper's sections 3-4 (one cell
  pair, Fig. 2, eq. 29-33) - ``python -m fmmjax pairs``;
- :mod:`fmmjax.lab.drift`, :mod:`fmmjax.lab.drift_report`: sections 5-6 (the centre-of-mass
  drift of the star, eq. 36-38, 53) - ``python -m fmmjax drift``;
- :mod:`fmmjax.lab.stability`: extreme and bad input, each case with its stated expectation -
  ``python -m fmmjax stability``;
- :mod:`fmmjax.lab.tables`: the one table writer the reports share.

Nothing in the library imports from here.
"""
