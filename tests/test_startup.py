"""What a command imports before it does anything: commands that never compile a network do not
load torch.compile's machinery (torch._dynamo), which takes seconds to import."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("command", ["evaluate", "localize", "predict", "check", "score"])
def test_commands_that_do_not_train_leave_dynamo_out(command):
    code = (f"import sys, fastv2c.cli.{command}, fastv2c.train.localizer, fastv2c.runtime.estimator\n"
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_the_train_package_still_gives_its_names():
    code = ("import sys, fastv2c.train as T\n"
            "print('torch._dynamo' in sys.modules, T.TrainConfig.__name__, T.train.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "TrainConfig", "fastv2c.train.trainer"]
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        import fastv2c.train as T
        T.nothing
