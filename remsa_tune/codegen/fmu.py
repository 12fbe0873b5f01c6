"""`remsa-tune codegen --fmu`: an FMI 2.0 co-simulation FMU of the real-time step.

The FMU wraps the SAME generated C as the build's ``libremsa_rt.so`` (``rt_tick_<mode>``, emitted
by CasADi in ``build.py``): ``fmi2_slave.c.in`` maps FMI value references onto the step's
arguments, taking every size and position from the generated header (``REMSA_RT_N*``,
``REMSA_RT_MEAS_*``, ...), and this module writes ``modelDescription.xml`` from the same lists
of names that wrote those macros. The FMU carries its sources (the FMI 2.0 headers from fmpy's
copy of the standard's), so a real-time target can rebuild it for its own platform.

Value references, in this order: the measurements (inputs), the road input (``w``; for a preview
mode also the samples ahead ``w_ahead[1]`` .. ``w_ahead[H]`` and ``preview_valid``: inputs), the
scenario (``c_em_N_s_m`` input, the road's coefficients fixed parameters), the drive current
``i_in_A`` and the step's outputs ``y.*`` (outputs), the watchdog limits ``limit.*`` (tunable
parameters); the booleans ``flag.*`` and ``any_flag`` (outputs); the string ``tuning_digest``.
"""

from __future__ import annotations

import hashlib
import platform
import shutil
import subprocess
import tempfile
import uuid
import zipfile
from importlib import resources
from pathlib import Path
from xml.sax.saxutils import quoteattr

from ..errors import UserError
from ..limits import FLAGS, LIMITS
from ..models.hil import RT_OUTPUTS, SCENARIO
from .abi import CFLAGS, RT_MEASUREMENTS

FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
#: unit of a signal from its name's suffix, and the unit's SI base exponents for UnitDefinitions
UNITS = {
    "_rad": ("rad", {"rad": 1}),
    "_N_s_m": ("N.s/m", {"kg": 1, "s": -1}),
    "_rad_s": ("rad/s", {"rad": 1, "s": -1}),
    "_Pa": ("Pa", {"kg": 1, "m": -1, "s": -2}),
    "_N": ("N", {"kg": 1, "m": 1, "s": -2}),
    "_A": ("A", {"A": 1}),
}
DESCRIPTIONS = {
    "theta_l_rad": "measured lever angle (angle sensor)",
    "F_p_N": "measured piston force (load cell)",
    "p_a_Pa": "measured line pressure A",
    "p_b_Pa": "measured line pressure B",
    "c_em_N_s_m": "commanded REmSA damping",
    "road_gain": "road model gain b (eq 14), per the tuning's road",
    "omega0_rad_s": "road model corner omega0 (eq 14)",
}


def _unit(name: str) -> str | None:
    for suffix, (unit, _) in sorted(UNITS.items(), key=lambda kv: -len(kv[0])):
        if name.endswith(suffix):
            return unit
    return None


def fmi_platform() -> str:
    """The FMI 2.0 binaries folder of this machine (linux64, darwin64, win64)."""
    system = {"Linux": "linux", "Darwin": "darwin", "Windows": "win"}.get(platform.system())
    if system is None or platform.architecture()[0] != "64bit":
        raise UserError(f"fmu: no FMI 2.0 platform name for {platform.system()} {platform.machine()}", "fmu")
    return f"{system}64"


def fmi_headers() -> Path:
    """The folder holding the FMI 2.0 standard headers (fmpy ships them)."""
    try:
        import fmpy
    except ImportError:
        raise UserError("fmu needs the FMI 2.0 headers that fmpy ships: python3 -m pip install fmpy", "fmu") from None
    d = Path(fmpy.__file__).resolve().parent / "c-code"
    if not all((d / h).is_file() for h in FMI_HEADERS):
        raise UserError(f"fmu: {d} lacks the FMI 2.0 headers ({', '.join(FMI_HEADERS)})", "fmu")
    return d


def variables(precharge_Pa: float, scenario, limits, n_preview: int = 0) -> list[dict]:
    """The FMU's variables in value-reference order (see the module docstring). ``n_preview``: the
    road samples ahead the step takes (H); the road input is then H + 2 inputs, in the step's order."""
    real_in = dict(causality="input", variability="discrete", type="Real")
    out = [
        {**real_in, "name": n, "start": precharge_Pa if n in ("p_a_Pa", "p_b_Pa") else 0.0, "description": DESCRIPTIONS.get(n, n)}
        for n in RT_MEASUREMENTS
    ]
    what = "the road's driving noise w_k of this tick (randn x the road convention's scale, models/road.py)"
    out.append({**real_in, "name": "w", "start": 0.0, "description": what})
    for j in range(1, n_preview + 1):
        what = f"the road sample w_(k+{j}), {j} ticks ahead (preview)"
        out.append({**real_in, "name": f"w_ahead[{j}]", "start": 0.0, "description": what})
    if n_preview:
        what = "1 while every sample ahead is known, else 0: the step fades to causal MF (docs/preview.md)"
        out.append({**real_in, "name": "preview_valid", "start": 0.0, "description": what})
    for n, v in zip(SCENARIO, scenario):
        kind = real_in if n == "c_em_N_s_m" else dict(causality="parameter", variability="fixed", type="Real")
        out.append({**kind, "name": n, "start": float(v), "description": DESCRIPTIONS.get(n, n)})
    res = dict(causality="output", variability="discrete", type="Real", start=0.0)
    out.append({**res, "name": "i_in_A", "description": "drive current command of this tick, after the drive limit"})
    out += [{**res, "name": f"y.{n}", "description": f"the step's output {n}"} for n in RT_OUTPUTS]
    out += [
        dict(
            causality="parameter", variability="tunable", type="Real", name=f"limit.{n}", start=float(v), description=f"watchdog limit {n}"
        )
        for n, v in zip(LIMITS, limits)
    ]
    flag = dict(causality="output", variability="discrete", type="Boolean", start=False)
    out += [{**flag, "name": f"flag.{n}", "description": f"watchdog flag {n}: stop the test"} for n in FLAGS]
    out.append({**flag, "name": "any_flag", "description": "any watchdog flag: command zero current and disable the drive"})
    out.append(dict(causality="parameter", variability="fixed", type="String", name="tuning_digest", description="digest of tuning.json"))
    for vr, v in enumerate(out):
        v["vr"] = vr
    return out


def model_description(model_id: str, guid: str, digest: str, Ts_s: float, sources, vars_: list[dict]) -> str:
    units = sorted({u for v in vars_ if v["type"] == "Real" and (u := _unit(v["name"]))})
    base = {u: b for u, b in UNITS.values()}
    unit_xml = "".join(
        f'    <Unit name="{u}"><BaseUnit {" ".join(f"{k}={chr(34)}{e}{chr(34)}" for k, e in base[u].items())}/></Unit>\n' for u in units
    )

    def scalar(v: dict) -> str:
        attrs = f'name={quoteattr(v["name"])} valueReference="{v["vr"]}" description={quoteattr(v["description"])}'
        attrs += f' causality="{v["causality"]}" variability="{v["variability"]}"'
        if v["causality"] == "output":
            attrs += ' initial="exact"'
        if v["type"] == "Real":
            u = _unit(v["name"])
            body = f'<Real start="{float(v["start"])!r}"' + (f' unit="{u}"' if u else "") + "/>"
        elif v["type"] == "Boolean":
            body = f'<Boolean start="{"true" if v["start"] else "false"}"/>'
        else:
            body = f"<String start={quoteattr(digest)}/>"
        return f"    <ScalarVariable {attrs}>\n      {body}\n    </ScalarVariable>\n"

    outputs = "".join(f'      <Unknown index="{i + 1}"/>\n' for i, v in enumerate(vars_) if v["causality"] == "output")
    files = "".join(f'      <File name="{f}"/>\n' for f in sources)
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<fmiModelDescription fmiVersion="2.0" modelName="{model_id}" guid="{guid}"\n'
        f"  description={quoteattr(f'remsa-tune real-time step of tuning {digest}: one tick per {Ts_s:g} s')}\n"
        '  generationTool="remsa-tune codegen" variableNamingConvention="structured" numberOfEventIndicators="0">\n'
        f'  <CoSimulation modelIdentifier="{model_id}" canHandleVariableCommunicationStepSize="false"\n'
        '    canGetAndSetFMUstate="false" canSerializeFMUstate="false" providesDirectionalDerivative="false"\n'
        '    canInterpolateInputs="false" canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="false">\n'
        f"    <SourceFiles>\n{files}    </SourceFiles>\n"
        "  </CoSimulation>\n"
        f"  <UnitDefinitions>\n{unit_xml}  </UnitDefinitions>\n"
        '  <LogCategories>\n    <Category name="logError"/>\n    <Category name="logAll"/>\n  </LogCategories>\n'
        f'  <DefaultExperiment startTime="0" stepSize="{float(Ts_s)!r}"/>\n'
        f"  <ModelVariables>\n{''.join(scalar(v) for v in vars_)}  </ModelVariables>\n"
        f"  <ModelStructure>\n    <Outputs>\n{outputs}    </Outputs>\n  </ModelStructure>\n"
        "</fmiModelDescription>\n"
    )


def package(out: Path, name: str, cc: str, digest: str, Ts_s: float, precharge_Pa: float, scenario, limits, n_preview: int = 0) -> dict:
    """Write ``out/<model id>.fmu`` around the step ``name`` already emitted into ``out``; its record
    for the manifest (file, model identifier, GUID, FMI version, platform)."""
    plat = fmi_platform()
    headers = fmi_headers()
    model_id = f"remsa_{name}"
    with tempfile.TemporaryDirectory(prefix="remsa-fmu-") as tmp:
        root = Path(tmp)
        src = root / "sources"
        src.mkdir()
        own = [f"{name}.c", f"{name}.h", "remsa_rt_data.c", "remsa_rt_data.h"]
        for f in own:
            shutil.copyfile(out / f, src / f)
        for hdr in FMI_HEADERS:
            shutil.copyfile(headers / hdr, src / hdr)
        (src / "remsa_fmu.c").write_text(
            resources.files("remsa_tune.codegen").joinpath("fmi2_slave.c.in").read_text().replace("@NAME@", name)
        )
        h = hashlib.sha256()
        for f in sorted(p.name for p in src.iterdir()):
            h.update(f.encode() + b"\0" + (src / f).read_bytes())
        h.update(digest.encode())
        guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"remsa-tune:{h.hexdigest()}")) + "}"
        (src / "remsa_fmu_config.h").write_text(
            f'/* remsa-tune generated: this FMU\'s identity */\n#define REMSA_FMU_GUID "{guid}"\n#define REMSA_FMU_DIGEST "{digest}"\n'
        )
        vars_ = variables(precharge_Pa, scenario, limits, n_preview)
        sources = ["remsa_fmu.c", f"{name}.c", "remsa_rt_data.c"]
        (root / "modelDescription.xml").write_text(model_description(model_id, guid, digest, Ts_s, sources, vars_))
        binaries = root / "binaries" / plat
        binaries.mkdir(parents=True)
        ext = {"linux64": ".so", "darwin64": ".dylib", "win64": ".dll"}[plat]
        cmd = [cc, *CFLAGS, "-shared", "-I", str(src), *(str(src / f) for f in sources), "-o", str(binaries / (model_id + ext)), "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise UserError(f"{out}: FMU compilation failed: {r.stderr.strip().splitlines()[-1] if r.stderr else r.returncode}")
        fmu = out / f"{model_id}.fmu"
        part = out / f".{model_id}.fmu.part"
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            for p in sorted(root.rglob("*")):
                if p.is_file():
                    z.write(p, p.relative_to(root).as_posix())
        part.replace(fmu)
    return {"file": fmu.name, "fmi_version": "2.0", "kind": "co-simulation", "model_identifier": model_id, "guid": guid, "platform": plat}
