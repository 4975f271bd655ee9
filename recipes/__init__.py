"""The recipes and calibration files shipped with microalign, as package data.

``microalign recipes`` lists them, ``microalign recipes copy NAME DIR`` starts a recipe of your
own from one, ``microalign run NAME`` runs one by name, and a recipe's ``calibration: paper``
names ``calibration/paper.yaml`` here. This package holds no code.
"""
