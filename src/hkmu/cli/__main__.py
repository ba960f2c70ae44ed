"""``python -m hkmu.cli``: the command line (:func:`hkmu.cli.app.run`)."""

from hkmu.cli.app import run

run()
