"""The runtime type checker the suite runs every danceestim/sim function under (jaxtyping's
pytest hook, ``--jaxtyping-packages=danceestim,sim,typecheck.checker`` in pyproject).

beartype, with PEP 484's numeric tower (an ``int`` is acceptable where ``float`` is annotated,
as the typing spec says).
"""

from beartype import BeartypeConf, beartype

checker = beartype(conf=BeartypeConf(is_pep484_tower=True))
