"""``python -m datagen.cli ...``: the same as ``hybrid-datagen ...`` (the pipelines run it so)."""

from . import main

main()
