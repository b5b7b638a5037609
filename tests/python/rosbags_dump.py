"""Dump every message of a recording, decoded by `rosbags`, as canonical JSON.

    rosbags_dump.py BAG OUT.jsonl [--distro ros2_humble]

BAG is a ROS 2 bag directory, a lone .mcap/.db3 file or a ROS 1 .bag.
One line per message in log-time order:

    {"topic":"/x","log_time":123,"value":<canonical JSON>}

rendered exactly as the Rust `Value::to_canonical_json` renders a decoded
message (field order = definition order, floats in Rust's shortest
round-trip `{:?}` form, float32 values as the f32's own shortest form,
NaN/Inf as the strings "NaN"/"inf"/"-inf", byte arrays as lists), so the
native decoders can be compared byte for byte. A topic rosbags cannot
decode gives one line {"topic":..,"error":..} and no message lines; a bag
rosbags cannot open gives a single {"bag_error":..} line and exit status 3.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore


def _rust_float(digits: str, exp: int, negative: bool) -> str:
    """Rust's `{:?}` for a float given its shortest digits d1d2... and the
    decimal exponent of d1 (value = 0.d1d2... * 10**(exp+1))."""
    sign = '-' if negative else ''
    digits = digits.rstrip('0') or '0'
    if digits == '0':
        return f'{sign}0.0'
    # Rust switches to exponent form below 1e-4 and from 1e16 on.
    if exp < -4 or exp >= 16:
        mant = digits[0] + ('.' + digits[1:] if len(digits) > 1 else '')
        return f'{sign}{mant}e{exp}'
    if exp < 0:
        return f'{sign}0.{"0" * (-exp - 1)}{digits}'
    intpart = digits[: exp + 1].ljust(exp + 1, '0')
    frac = digits[exp + 1 :] or '0'
    return f'{sign}{intpart}.{frac}'


def _split_sci(text: str) -> tuple[str, int, bool]:
    """'-1.2345e+03' -> ('12345', 3, True)."""
    negative = text.startswith('-')
    text = text.lstrip('-')
    mant, _, exp = text.partition('e')
    whole, _, frac = mant.partition('.')
    return whole + frac, int(exp or 0), negative


def f64_text(x: float) -> str:
    if math.isnan(x):
        return '"NaN"'
    if math.isinf(x):
        return '"inf"' if x > 0 else '"-inf"'
    # Python's repr is the shortest round-trip form too; only the layout
    # differs, so take its digits through the scientific form.
    return _rust_float(*_half_up(x, *_split_sci(_shortest_sci(repr(x))), lambda t: float(t) == x))


def _half_up(x: float, digits: str, exp: int, negative: bool, roundtrips) -> tuple[str, int, bool]:
    """Among equally short round-trip forms, Python (and numpy) round an
    exact tie to even, Rust rounds it up: redo the rounding half-up and
    keep it when it still round-trips."""
    from decimal import ROUND_HALF_UP, Decimal, localcontext  # noqa: PLC0415

    digits = digits.rstrip('0') or '0'
    if digits == '0':
        return digits, exp, negative
    with localcontext() as ctx:
        ctx.prec = len(digits)
        ctx.rounding = ROUND_HALF_UP
        d = +Decimal(float(x))
    sign, dtuple, dexp = d.as_tuple()
    cand = ''.join(map(str, dtuple)).rstrip('0') or '0'
    cexp = dexp + len(dtuple) - 1
    text = f'{"-" if sign else ""}{cand[0]}.{cand[1:] or "0"}e{cexp}'
    if len(cand) <= len(digits) and roundtrips(text):
        return cand, cexp, bool(sign)
    return digits, exp, negative


def _shortest_sci(r: str) -> str:
    """A Python repr (positional or scientific) in scientific form with the
    same digits."""
    if 'e' in r or 'E' in r:
        return r
    negative = r.startswith('-')
    r = r.lstrip('-')
    whole, _, frac = r.partition('.')
    digits = (whole + frac).lstrip('0')
    if not digits:
        return ('-' if negative else '') + '0e0'
    # Exponent of the first significant digit.
    if whole.strip('0'):
        exp = len(whole.lstrip('0')) - 1
    else:
        exp = -(len(frac) - len(frac.lstrip('0')) + 1)
    digits = digits.rstrip('0') or '0'
    mant = digits[0] + ('.' + digits[1:] if len(digits) > 1 else '')
    return f'{"-" if negative else ""}{mant}e{exp}'


def f32_text(x: float | np.floating) -> str:
    v = np.float32(x)
    if np.isnan(v):
        return '"NaN"'
    if np.isinf(v):
        return '"inf"' if v > 0 else '"-inf"'
    sci = np.format_float_scientific(v, unique=True, trim='-')
    return _rust_float(*_half_up(float(v), *_split_sci(sci), lambda t: np.float32(t) == v))


def render(value: object, out: list[str], ftype: str | None = None) -> None:
    """Append the canonical JSON of `value`; `ftype` is the ROS base type
    of a float field (float32 vs float64)."""
    if isinstance(value, bool | np.bool_):
        out.append('true' if value else 'false')
    elif isinstance(value, int | np.integer):
        # ROS 2 `byte` is an octet; rosbags hands it out as int8.
        out.append(str(int(value) & 0xFF if ftype == 'byte' else int(value)))
    elif isinstance(value, float | np.floating):
        is32 = ftype == 'float32' or isinstance(value, np.float32)
        out.append(f32_text(value) if is32 else f64_text(float(value)))
    elif isinstance(value, str):
        out.append(json.dumps(value, ensure_ascii=False))
    elif isinstance(value, np.ndarray):
        out.append('[')
        ftype = ftype or ''
        is32 = value.dtype == np.float32
        for i, x in enumerate(value.tolist()):
            if i:
                out.append(',')
            if value.dtype.kind == 'f':
                out.append(f32_text(x) if is32 else f64_text(x))
            elif value.dtype.kind == 'b':
                out.append('true' if x else 'false')
            elif ftype == 'byte':
                out.append(str(int(x) & 0xFF))
            else:
                out.append(str(int(x)))
        out.append(']')
    elif isinstance(value, list | tuple):
        out.append('[')
        for i, x in enumerate(value):
            if i:
                out.append(',')
            render(x, out, ftype)
        out.append(']')
    elif hasattr(value, '__dataclass_fields__'):
        types = _field_types(value)
        out.append('{')
        # Constants are ClassVar pseudo-fields: not part of the message.
        names = _field_names(value)
        for i, name in enumerate(names):
            if i:
                out.append(',')
            out.append(json.dumps(name, ensure_ascii=False))
            out.append(':')
            render(getattr(value, name), out, types.get(name))
        out.append('}')
    else:
        msg = f'cannot render {type(value)!r}'
        raise TypeError(msg)


_TYPES: dict[str, dict[str, str]] = {}
_STORE = None


def _field_names(msg: object) -> list[str]:
    """Message fields in definition order; rosbags' dataclasses also carry
    the constants, which are not part of the message."""
    typename = getattr(msg, '__msgtype__', None)
    if typename is not None and _STORE is not None:
        try:
            return [name for name, _ in _STORE.get_msgdef(typename).fields]
        except Exception:  # noqa: BLE001, S110 - fall back to the dataclass
            pass
    return [f.name for f in dataclasses.fields(msg) if not f.name.startswith('__')]


def _field_types(msg: object) -> dict[str, str]:
    """Field name -> base type name for the float fields of `msg`'s type."""
    typename = getattr(msg, '__msgtype__', None)
    if typename is None or _STORE is None:
        return {}
    if typename not in _TYPES:
        fields: dict[str, str] = {}
        try:
            msgdef = _STORE.get_msgdef(typename)
            for name, desc in msgdef.fields:
                base = desc
                # (BASE, (name, bound)) | (ARRAY/SEQUENCE, (subdesc, n))
                while base[0] != 1 and isinstance(base[1], tuple) and isinstance(base[1][0], tuple):
                    base = base[1][0]
                if base[0] == 1:
                    fields[name] = base[1][0]
        except Exception:  # noqa: BLE001 - unknown types render by value type
            pass
        _TYPES[typename] = fields
    return _TYPES[typename]


def _read(paths: list[Path], default, is2: bool) -> tuple[list[tuple[str, int, str]], dict[str, str]]:
    global _STORE  # noqa: PLW0603
    rows: list[tuple[str, int, str]] = []
    failed: dict[str, str] = {}
    with AnyReader(paths, default_typestore=default) as reader:
        _STORE = reader.typestore
        for conn, log_time, raw in reader.messages():
            if conn.topic in failed:
                continue
            msgtype = conn.msgtype
            # ROS 2 names are pkg/msg/Type; some bags record pkg/Type.
            if is2 and msgtype.count('/') == 1:
                msgtype = msgtype.replace('/', '/msg/')
            try:
                msg = reader.deserialize(raw, msgtype)
                parts: list[str] = []
                render(msg, parts)
            except Exception as err:  # noqa: BLE001 - recorded per topic
                failed[conn.topic] = f'{type(err).__name__}: {err}'
                rows = [x for x in rows if x[0] != conn.topic]
                continue
            rows.append((conn.topic, int(log_time), ''.join(parts)))
        counts = {c.topic: c.msgcount for c in reader.connections}
    return rows, failed, counts


def _read_per_topic(bag: Path) -> tuple[list[tuple[str, int, str]], dict[str, str], dict[str, int]]:
    global _STORE  # noqa: PLW0603
    from rosbags.rosbag2 import Reader  # noqa: PLC0415
    from rosbags.typesys import get_types_from_msg  # noqa: PLC0415

    store = get_typestore(Stores.EMPTY)
    failed: dict[str, str] = {}
    rows: list[tuple[str, int, str]] = []
    with Reader(bag) as reader:
        for conn in reader.connections:
            try:
                store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
            except Exception as err:  # noqa: BLE001 - recorded per topic
                failed[conn.topic] = f'{type(err).__name__}: {err}'
        _STORE = store
        for conn, log_time, raw in reader.messages():
            if conn.topic in failed:
                continue
            try:
                parts: list[str] = []
                render(store.deserialize_cdr(raw, conn.msgtype), parts)
            except Exception as err:  # noqa: BLE001 - recorded per topic
                failed[conn.topic] = f'{type(err).__name__}: {err}'
                rows = [x for x in rows if x[0] != conn.topic]
                continue
            rows.append((conn.topic, int(log_time), ''.join(parts)))
        counts = {c.topic: c.msgcount for c in reader.connections}
    return rows, failed, counts


def dump(bag: Path, distro: str | None = None) -> tuple[list[tuple[str, int, str]], dict[str, str]]:
    """(topic, log_time, canonical JSON) per message in log-time order, and
    topic -> error for topics rosbags cannot decode. Raises when the bag
    cannot be opened at all."""
    bag = Path(bag)
    is2 = bag.suffix != '.bag'
    if distro is None:
        distro = 'ros2_humble' if is2 else 'ros1_noetic'
    default = get_typestore(Stores(distro))
    try:
        rows, failed, counts = _read([bag], default, is2)
    except Exception as err:
        if not is2 or 'Could not parse' not in str(err):
            raise
        # One definition rosbags cannot parse (e.g. a service event type)
        # makes AnyReader refuse the whole bag; decode the other topics.
        rows, failed, counts = _read_per_topic(bag)
    got = {t for t, _, _ in rows}
    missing = {t for t, n in counts.items() if n and t not in got and t not in failed}
    if bag.is_dir() and missing:
        # rosbags drops the messages of a topic whose QoS in metadata.yaml
        # differs from the storage file's copy; read those topics from the
        # storage files themselves.
        import yaml  # noqa: PLC0415

        meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        for rel in meta['relative_file_paths']:
            frows, ffailed, _ = _read([bag / Path(rel).name], default, is2)
            rows += [r for r in frows if r[0] in missing]
            failed.update({t: e for t, e in ffailed.items() if t in missing})
        rows = [r for r in rows if r[0] not in failed]
        rows.sort(key=lambda r: r[1])
    return rows, failed


def main() -> int:
    bag = Path(sys.argv[1])
    out_path = Path(sys.argv[2])
    distro = sys.argv[sys.argv.index('--distro') + 1] if '--distro' in sys.argv else None
    try:
        rows, failed = dump(bag, distro)
    except Exception as err:  # noqa: BLE001 - the bag as a whole is rejected
        out_path.write_text(json.dumps({'bag_error': f'{type(err).__name__}: {err}'}) + '\n')
        return 3
    lines = [f'{_prefix(t)}{lt},"value":{v}}}' for t, lt, v in rows]
    for topic, err in sorted(failed.items()):
        lines.append(json.dumps({'topic': topic, 'error': err}, ensure_ascii=False))
    out_path.write_text(''.join(x + '\n' for x in lines))
    return 0


def _prefix(topic: str) -> str:
    return '{"topic":' + json.dumps(topic, ensure_ascii=False) + ',"log_time":'


if __name__ == '__main__':
    sys.exit(main())
