"""Messages as YAML, the way ``ros2 topic echo`` prints them (rosidl_runtime_py's message_to_yaml).

Fields in .msg order; sequences longer than ``truncate_length`` are cut there and end with an
``'...'`` item (strings and bytes end with ``...``); ``no_arr`` replaces each array by a summary such
as ``<sequence type: uint8, length: 28224>``; ``no_str`` replaces strings by ``<string length: <N>>``.
"""
from __future__ import annotations

import array
import sys

import yaml

DEFAULT_TRUNCATE_LENGTH = 128


def is_message(value) -> bool:
    return hasattr(value, "get_fields_and_field_types") and hasattr(value, "SLOT_TYPES")


def _type_name(slot_type) -> str:
    if hasattr(slot_type, "typename"):  # BasicType
        return slot_type.typename
    if hasattr(slot_type, "namespaced_name"):  # NamespacedType
        return "/".join(slot_type.namespaced_name())
    kind = type(slot_type).__name__
    if "WString" in kind:
        return "wstring"
    if "String" in kind:
        return "string"
    return getattr(slot_type, "name", "unknown")


def _array_summary(value, slot_type) -> str:
    kind = type(slot_type).__name__
    inner = _type_name(getattr(slot_type, "value_type", None))
    if kind == "Array":
        return f"<array type: {inner}[{slot_type.size}]>"
    if kind == "BoundedSequence":
        return f"<sequence type: {inner}[{slot_type.maximum_size}], length: {len(value)}>"
    return f"<sequence type: {inner}, length: {len(value)}>"


def to_plain(value, *, slot_type=None, truncate_length: int | None = DEFAULT_TRUNCATE_LENGTH,
             no_arr: bool = False, no_str: bool = False):
    """A message (or one field's value) as dicts, lists and scalars that YAML can print."""
    opts = dict(truncate_length=truncate_length, no_arr=no_arr, no_str=no_str)
    if is_message(value):
        return {name: to_plain(getattr(value, name), slot_type=st, **opts)
                for name, st in zip(value.get_fields_and_field_types(), value.SLOT_TYPES)}
    if isinstance(value, bytes):  # a `byte` field, or a raw byte string
        text = "".join(chr(c) for c in value[:truncate_length])
        return text + "..." if truncate_length is not None and len(value) > truncate_length else text
    if isinstance(value, str):
        if no_str:
            return f"<string length: <{len(value)}>>"
        if truncate_length is not None and len(value) > truncate_length:
            return value[:truncate_length] + "..."
        return value
    if isinstance(value, (list, tuple, array.array)) or type(value).__name__ == "ndarray":
        if no_arr and slot_type is not None:
            return _array_summary(value, slot_type)
        items = list(value)
        cut = truncate_length is not None and len(items) > truncate_length
        out = [to_plain(v, **opts) for v in (items[:truncate_length] if cut else items)]
        return out + ["..."] if cut else out
    if type(value).__module__ == "numpy":  # an element of a fixed-size array: np.float64 -> float
        return value.item()
    return value


def to_yaml(value, *, flow_style: bool = False, **opts) -> str:
    """``value`` as ``ros2 topic echo`` prints it, without the ``---`` separator."""
    plain = to_plain(value, **opts)
    if isinstance(plain, (dict, list)):
        return yaml.safe_dump(plain, sort_keys=False, allow_unicode=True, width=sys.maxsize,
                              default_flow_style=flow_style)
    return f"{plain}\n"  # a single field: its value alone, as ros2cli prints it
