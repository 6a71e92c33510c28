"""LightningCLI entry point: ``vrob fit --config cfg.yaml`` / ``python -m lightning_vrob.cli fit ...``.

Lightning's own command line, with the library's defaults filled in:

- ``model``: any LightningModule by ``class_path`` (default :class:`~lightning_vrob.module.MultiViewVLAModule`);
  the callbacks need only the policy protocol (``action_loss`` and ``predict_action_chunk``), so your own module
  works as well;
- ``data``: any LightningDataModule by ``class_path`` (default :class:`~lightning_vrob.data.MultiViewDataModule`);
- ``trainer``: every ``Trainer`` flag, ``trainer.callbacks`` as a list of ``class_path`` entries
  (``lightning_vrob.callbacks.FastATCallback``, ``ViewSwapCallback``, ``ViewRelianceProbe``,
  ``ClosedLoopEvalCallback``, ``CollapseAlarm`` or any Lightning callback);
- subcommands ``fit`` and ``validate``, each with ``--ckpt_path`` (``fit --ckpt_path last.ckpt`` resumes), read with
  ``torch.load(weights_only=True)`` unless ``--weights_only false`` is given;
- ``seed_everything`` defaults to 0 (Lightning's default draws a random seed), and the resolved
  ``config.yaml`` written next to the logs may be overwritten, so a run resumed in its own folder starts.

The folder you run from is importable (appended to ``sys.path``), so ``class_path: my_policy.MyPolicy`` finds a
``my_policy.py`` next to you, as ``python -m`` would. A complete example, run by the test suite:
``docs/cli_example.yaml`` with the user-written module ``docs/my_policy.py``::

    cd docs && vrob fit --config cli_example.yaml --data.paths /path/to/libero_object
    vrob fit --config cli_example.yaml --trainer.max_steps 20000 --ckpt_path runs/.../last.ckpt   # resume
    vrob validate --config cli_example.yaml --ckpt_path runs/.../last.ckpt
    vrob fit --help                                    # every option; --model.help CLASS for a model's own
"""

from __future__ import annotations

import os
import sys
from typing import Any

from lightning.pytorch.cli import ArgsType, LightningArgumentParser, LightningCLI
from typing_extensions import override

DEFAULT_MODEL = "lightning_vrob.module.MultiViewVLAModule"
DEFAULT_DATA = "lightning_vrob.data.MultiViewDataModule"
SUBCOMMANDS = ("fit", "validate")


class VrobCLI(LightningCLI):
    """:class:`~lightning.pytorch.cli.LightningCLI` with the library's model and datamodule as defaults.

    Any LightningModule / LightningDataModule is accepted by ``class_path``; only ``fit`` and ``validate`` are
    offered (the policy module defines no test or predict step).
    """

    @staticmethod
    @override
    def subcommands() -> dict[str, set[str]]:
        return {k: v for k, v in LightningCLI.subcommands().items() if k in SUBCOMMANDS}

    @override
    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.set_defaults({"model": {"class_path": DEFAULT_MODEL}, "data": {"class_path": DEFAULT_DATA}})

    @override
    def before_instantiate_classes(self) -> None:
        # --ckpt_path is read with torch.load(weights_only=True) unless --weights_only false is given: never
        # unpickle code from a checkpoint (Lightning passes None, i.e. torch's own default, otherwise)
        if self.subcommand is not None:
            sub = self.config[self.subcommand]
            if "weights_only" in sub and sub["weights_only"] is None:
                sub["weights_only"] = True


def cli_main(args: ArgsType = None, *, run: bool = True, **cli_kwargs: Any) -> VrobCLI:
    """Run the command line (``args=None`` reads ``sys.argv``); returns the CLI (``.trainer``, ``.model``, ...).

    Args:
        args: command-line style list (``["fit", "--config", "cfg.yaml"]``) or a dict, as LightningCLI takes.
        run: run the subcommand (False: parse and instantiate only; then ``args`` has no subcommand).
        **cli_kwargs: further :class:`~lightning.pytorch.cli.LightningCLI` arguments.
    """
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.append(cwd)  # appended, never first: a file here cannot shadow an installed package
    kwargs: dict[str, Any] = {
        "model_class": None,
        "datamodule_class": None,
        "seed_everything_default": 0,
        "save_config_kwargs": {"overwrite": True},
        "run": run,
    }
    kwargs.update(cli_kwargs)
    return VrobCLI(args=args, **kwargs)


def main(args: ArgsType = None) -> None:
    """The ``vrob`` console script and ``python -m lightning_vrob.cli`` (see :func:`cli_main`)."""
    cli_main(args)


if __name__ == "__main__":
    main()
