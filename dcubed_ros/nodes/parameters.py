"""A node's parameters, declared from its YAML defaults and checked against them.

On the command line `-p rate:=2` is an integer and `-p rate:=2.0` a float, and rclpy refuses an integer where
the default is a float (with a traceback), while a number where a string is due, or a word where a number is,
would otherwise surface later as a bare `int()` error, or after a log file was opened. So every scalar is
declared with dynamic typing and checked here, before the node does anything: each value comes back as its
default's type, or the node stops with a `ParameterError` that names the parameter, the value and what it takes.
"""
import math


class ParameterError(ValueError):
    """A parameter of the wrong type or an impossible value: says which, what it got, what it takes."""


def _kind(default) -> str:
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a finite number"
    if isinstance(default, str):
        return "a string"
    return "a list of strings"


def coerce(name: str, value, default):
    """`value` as the type of `default`: integers for floats, integral floats for integers and numbers for strings
    are accepted (`-p goal:=3` for a string goal name); anything else is a ParameterError."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = number and math.isfinite(value) and float(value).is_integer()
        value = int(value) if ok else value
    elif isinstance(default, float):
        ok = number and math.isfinite(value)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str) or number
        value = str(value) if number else value
    else:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        value = list(value) if ok else value
    if not ok:
        raise ParameterError(f"parameter '{name}' is {value!r} ({type(value).__name__}); it takes {_kind(default)} "
                             f"(default: {default!r})")
    return value


def declare(node, defaults: dict) -> dict:
    """Declare `defaults` on `node` and return every parameter's value, checked (`coerce`) against its default."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import InvalidParameterTypeException

    values = {}
    for name, default in defaults.items():
        scalar = isinstance(default, (bool, int, float, str))
        try:  # a list keeps its declared type (rclpy cannot infer one from a dynamic empty list)
            node.declare_parameter(name, default, ParameterDescriptor(dynamic_typing=scalar))
        except InvalidParameterTypeException as e:
            raise ParameterError(f"parameter '{name}': {e}; it takes {_kind(default)} (default: {default!r})") from None
        values[name] = coerce(name, node.get_parameter(name).value, default)
    return values
