"""Small generated FBX files: an ASCII FBX 7.4 skeleton (Blender and the FBX SDK only write binary)."""

from __future__ import annotations


def _prop(name: str, value) -> str:
    if isinstance(value, int):
        return f'\t\t\tP: "{name}", "enum", "", "",{value}'
    return f'\t\t\tP: "{name}", "Vector3D", "Vector", "",{value[0]},{value[1]},{value[2]}'


def ascii_fbx(bones: list[tuple], unit_cm: float = 1.0) -> str:
    """An ASCII FBX with one LimbNode per (name, parent index or -1, local translation in file units
    [, {property: value}] e.g. {"PreRotation": (0, 0, 90), "Lcl Rotation": (a, b, c), "RotationOrder": 5})."""
    objs, conns = [], []
    for i, (name, parent, t, *more) in enumerate(bones):
        extra = "".join("\n" + _prop(k, v) for k, v in (more[0] if more else {}).items())
        uid = 1000 + i
        objs.append(f'''\tModel: {uid}, "Model::{name}", "LimbNode" {{
\t\tVersion: 232
\t\tProperties70:  {{
\t\t\tP: "Lcl Translation", "Lcl Translation", "", "A",{t[0]},{t[1]},{t[2]}{extra}
\t\t}}
\t}}
\tNodeAttribute: {uid + 5000}, "NodeAttribute::{name}", "LimbNode" {{
\t\tTypeFlags: "Skeleton"
\t}}''')
        conns.append(f'\tC: "OO",{uid + 5000},{uid}')
        conns.append(f'\tC: "OO",{uid},{1000 + parent if parent >= 0 else 0}')
    return f'''; FBX 7.4.0 project file
FBXHeaderExtension:  {{
\tFBXHeaderVersion: 1003
\tFBXVersion: 7400
}}
GlobalSettings:  {{
\tVersion: 1000
\tProperties70:  {{
\t\tP: "UpAxis", "int", "Integer", "",1
\t\tP: "UnitScaleFactor", "double", "Number", "",{unit_cm}
\t}}
}}
Objects:  {{
''' + "\n".join(objs) + '''
}
Connections:  {
''' + "\n".join(conns) + "\n}\n"
