"""The ``vkd`` command (:mod:`vkd_train.cli.main`) and ``vkd demo`` (:mod:`vkd_train.cli.demo`)."""
from vkd_train.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
