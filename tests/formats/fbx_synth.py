"""Small generated FBX files: an ASCII FBX 7.4 skeleton (Blender and the FBX SDK only write binary)."""

from __future__ import annotations


def ascii_fbx(bones: list[tuple[str, int, tuple[float, float, float]]], unit_cm: float = 1.0) -> str:
    """An ASCII FBX with one LimbNode per (name, parent index or -1, local translation in file units)."""
    objs, conns = [], []
    for i, (name, parent, t) in enumerate(bones):
        uid = 1000 + i
        objs.append(f'''\tModel: {uid}, "Model::{name}", "LimbNode" {{
\t\tVersion: 232
\t\tProperties70:  {{
\t\t\tP: "Lcl Translation", "Lcl Translation", "", "A",{t[0]},{t[1]},{t[2]}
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
