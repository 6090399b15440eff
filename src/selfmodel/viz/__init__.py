"""Seeing the self-model: headless renders (:mod:`.render`), the paper's figures from the
stages' JSON (:mod:`.figures`), the interactive web viewer (:mod:`.viewer`, needs the
``view`` extra: viser; what it draws besides the belief in :mod:`.viewer_scene`, what it asks
of the tasks and damage stages in :mod:`.viewer_tasks`) and the run report (:mod:`.report`).

Submodules are imported on use; importing :mod:`selfmodel.viz` costs nothing."""
