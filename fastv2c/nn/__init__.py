"""The networks: FastV2CNet (``stem`` -> ``trunk`` -> ``head``, :mod:`fastv2c.nn.model`), its first block on
the tiles near the hand (:mod:`fastv2c.nn.gather`), LocalizationNet (:mod:`fastv2c.nn.localization`),
BatchNorm folding (:mod:`fastv2c.nn.folding`) and the weights' files (:mod:`fastv2c.nn.weights`).

Imports torch; below the runtime, training and evaluation layers, which it never imports.
"""
