"""Client models (CreateAgent's ``model``): no server files, bounded memory, sane compiled models.

Every hostile model here is about 1 KB and is refused before it compiles: the tests assert the
status, the message and that the answer comes fast (nothing big was allocated or compiled).
"""

from __future__ import annotations

import time

import grpc
import mujoco
import numpy as np
import pytest

from recede.server.engine.registry import task_definition
from recede.server.rpc import client_models
from recede.server.rpc.client_models import MIB, ModelBudget, ModelBudgetError, load_client_model
from recede.server.tools.serve import create_server
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

TIMEOUT = 30.0  # seconds per call: a hang guard, not a speed requirement
FAST_S = 2.0  # a refusal before compile answers well within this, even on a loaded machine
BUDGET = ModelBudget(max_bytes=64 * MIB, data_copies=8)


def _particle(top: str = "", asset: str = "", world: str = "", sensor: str = "") -> str:
    """The particle task as one self-contained MJCF, with extra elements spliced in."""
    folder = task_definition("particle").xml_path.parent
    model = (folder / "model.xml").read_text()
    body = model[model.index(">", model.index("<mujoco")) + 1:model.rindex("</mujoco>")]
    xml = (folder / "task.xml").read_text().replace('<include file="model.xml"/>', body)
    xml = xml.replace('<mujoco model="particle task">',
                      f'<mujoco model="particle task">{top}<asset>{asset}</asset>', 1)
    return xml.replace("<worldbody>", f"<worldbody>{world}", 1).replace(
        "<sensor>", f"<sensor>{sensor}", 1)


def _mjb(model: mujoco.MjModel) -> bytes:
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


def _load(which: str, payload, budget: ModelBudget = BUDGET):
    return load_client_model(task_definition("particle"), which, payload, budget)


def _refused(which: str, payload, error: type[Exception], budget: ModelBudget = BUDGET) -> str:
    start = time.monotonic()
    with pytest.raises(error) as e:
        _load(which, payload, budget)
    assert time.monotonic() - start < FAST_S
    return str(e.value)


def test_the_plain_particle_model_loads_as_xml_and_as_mjb():
    task = _load("xml", _particle())
    assert task.spec.term_names == ("Position", "Velocity", "Control")
    assert _load("mjb", _mjb(task.model)).spec.term_names == task.spec.term_names


@pytest.mark.parametrize("element", [
    '<texture name="c" type="cube" fileright="/etc/hostname" fileleft="a.png" fileup="a.png" '
    'filedown="a.png" filefront="a.png" fileback="a.png"/>',
    '<texture name="c" type="cube" fileback="/nonexistent/a.png"/>',
    '<mesh name="m" file="/etc/hostname"/>',
    '<hfield name="h" file="/etc/hostname"/>',
])
def test_every_attribute_naming_a_file_is_refused_without_looking(element):
    details = _refused("xml", _particle(asset=element), client_models.InvalidArgumentError)
    tag, attribute = element[1:].split()[0], element.split()[-2 if "/>" in element else -1]
    first = next(a for a in element.split() if a.startswith("file")).split("=")[0]
    assert details.startswith(f"model.xml: <{tag} {first}=") and "server's files" in details, (
        details, attribute)


def test_directories_includes_and_plugins_are_refused_but_a_light_dir_is_not():
    for top, said in [('<compiler meshdir="/etc"/>', '<compiler meshdir="/etc">'),
                      ('<compiler assetdir="/nonexistent"/>', '<compiler assetdir='),
                      ('<include file="/etc/passwd"/>', '<include file="/etc/passwd">'),
                      ("<include/>", "<include> would read the server's files"),
                      ('<extension><plugin plugin="mujoco.pid"/></extension>', "plugins")]:
        assert said in _refused("xml", _particle(top=top), client_models.InvalidArgumentError)
    assert _load("xml", _particle(world='<light dir="0 0 -1"/>')).model.nlight == 2


def test_a_refusal_reads_the_same_whether_the_path_exists():
    exists = _refused("xml", _particle(asset='<texture name="c" fileup="/etc/hostname"/>'),
                      client_models.InvalidArgumentError)
    missing = _refused("xml", _particle(asset='<texture name="c" fileup="/no/such/file"/>'),
                       client_models.InvalidArgumentError)
    assert exists.replace("/etc/hostname", "X") == missing.replace("/no/such/file", "X")


def test_a_long_path_is_quoted_truncated():
    details = _refused("xml", _particle(asset=f'<mesh name="m" file="{"a" * 100_000}"/>'),
                       client_models.InvalidArgumentError)
    assert len(details) < 400 and "a" * 100 + "..." in details


@pytest.mark.parametrize(("snippet", "named"), [
    ({"asset": '<texture name="t" builtin="checker" width="20000" height="20000"/>'},
     '<texture name="t" width="20000" height="20000">'),
    ({"top": '<size nuserdata="100000000"/>'}, '<size nuserdata="100000000">'),
    ({"asset": '<hfield name="h" nrow="20000" ncol="20000" size="1 1 1 1"/>'},
     '<hfield name="h" nrow="20000" ncol="20000">'),
    ({"top": '<size memory="4G"/>'}, "<size memory="),
    ({"top": '<size njmax="100000"/>'}, '<size njmax="100000"'),
    ({"sensor": '<user name="big" dim="100000000" user="0 1 0 1"/>'}, "sensor 'big'"),
    ({"top": '<size nuser_geom="100000000"/>'}, '<size nuser_geom="100000000">'),
])
def test_a_model_over_the_memory_budget_is_refused_before_it_compiles(snippet, named):
    details = _refused("xml", _particle(**snippet), ModelBudgetError)
    assert named in details, details
    assert "at most 64.0 MiB (recede serve --max-model-memory)" in details, details


@pytest.mark.parametrize(("snippet", "limit"), [
    ({"top": '<size nkey="100000"/>'}, "at most 1,000"),
    ({"world": '<replicate count="1000"><replicate count="1000"><geom size=".1"/></replicate>'
               "</replicate>"}, "past 10,000 elements"),
    ({"world": '<flexcomp name="f" type="grid" count="1000 1000 1" spacing=".1 .1 .1" '
               'dim="2"/>'}, "past 10,000 elements"),
    ({"asset": '<mesh name="m" builtin="plate" params="30000 30000"/>'}, "at most 200,000"),
    ({"top": '<option iterations="1000000000"/>'}, '<option iterations="1000000000">'),
])
def test_compile_time_is_bounded_by_counts(snippet, limit):
    assert limit in _refused("xml", _particle(**snippet), ModelBudgetError)


def test_the_budget_scales_and_the_server_default_takes_the_builtin_tasks():
    texture = '<texture name="t" type="2d" builtin="checker" width="2000" height="2000"/>'
    with pytest.raises(ModelBudgetError):
        _load("xml", _particle(asset=texture), ModelBudget(max_bytes=32 * MIB, data_copies=8))
    assert _load("xml", _particle(asset=texture), ModelBudget(max_bytes=128 * MIB,
                                                              data_copies=8)).model.ntex == 1
    default = ModelBudget.for_server(client_models.DEFAULT_MAX_MODEL_MIB * MIB, nthread=16)
    for name in ("humanoid_walk", "quadruped_hill", "hand"):
        definition = task_definition(name)
        model = mujoco.MjModel.from_xml_path(str(definition.xml_path))
        load_client_model(definition, "mjb", _mjb(model), default)


def test_an_mjb_larger_than_the_budget_or_asking_for_a_huge_arena_is_refused():
    assert "model.mjb: " in _refused("mjb", b"\0" * (2 * MIB),
                                     ModelBudgetError, ModelBudget(max_bytes=MIB))
    model = _load("xml", _particle()).model
    spec = mujoco.MjSpec.from_string(_particle(top='<size memory="200M"/>'))
    assert "narena" in _refused("mjb", _mjb(spec.compile()), ModelBudgetError)
    assert model.narena < BUDGET.max_bytes


def test_an_mjb_with_a_name_that_is_not_utf8_is_invalid():
    raw = _mjb(_load("xml", _particle()).model)
    at = raw.index(b"Position")
    details = _refused("mjb", raw[:at] + b"\xff\xfe" + raw[at + 2:],
                       client_models.InvalidArgumentError)
    assert details.startswith("model.mjb: a name is not UTF-8"), details
    assert "\\xff\\xfesition" in details


def test_an_mjb_with_an_invalid_integrator_is_invalid_before_it_steps():
    model = _load("xml", _particle()).model
    model.opt.integrator = 99
    details = _refused("mjb", _mjb(model), client_models.InvalidArgumentError)
    assert details.startswith("model.mjb: opt.integrator is 99; expected one of 0 (mjINT_EULER)")


def test_an_mjb_whose_first_step_fails_is_invalid(monkeypatch):
    # Every enum checked, the first mj_step still catches what MuJoCo alone knows is wrong.
    monkeypatch.setattr(client_models, "_ENUM_FIELDS", ())
    model = _load("xml", _particle()).model
    model.opt.integrator = 99
    details = _refused("mjb", _mjb(model), client_models.InvalidArgumentError)
    assert details == "model.mjb: the model fails in its first mj_step: mj_step: invalid integrator"


@pytest.mark.parametrize(("user", "said"), [
    ("nan 5 0 10", "value 0 (norm) is nan"),
    ("0 nan 0 10", "value 1 (weight) is nan"),
    ("0 5 0 inf", "value 3 (hi) is inf"),
])
def test_a_cost_term_with_a_non_finite_user_value_is_invalid(user, said):
    xml = _particle().replace('user="0 5 0 10"', f'user="{user}"')
    details = _refused("xml", xml, client_models.TaskSpecError)
    assert details == ("cost term 'Position': user=\"norm weight lo hi [params...]\" values "
                       f"must be finite; {said}")
    model = mujoco.MjModel.from_xml_string(xml)  # the same through a compiled model
    assert _refused("mjb", _mjb(model), client_models.TaskSpecError) == details


def test_a_task_parameter_that_is_not_finite_is_invalid():
    xml = _particle().replace("<custom>", '<custom><numeric name="residual_Extra" data="nan"/>')
    assert _refused("xml", xml, client_models.TaskSpecError) == (
        "task parameter 'residual_Extra': value must be finite, got nan")


@pytest.fixture(scope="module")
def stub():
    server = create_server("127.0.0.1", 0, workers=2, max_agents=2, nthread=1,
                           max_model_bytes=64 * MIB)
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    yield agent_pb2_grpc.AgentStub(channel)
    channel.close()
    server.stop(grace=None)


def _status(stub, model: pb.Model) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as e:
        stub.CreateAgent(pb.CreateAgentRequest(task_id="particle", model=model), timeout=TIMEOUT)
    return e.value.code(), e.value.details()


def test_the_server_answers_each_trigger_with_its_status(stub):
    big = _particle(asset='<texture name="t" builtin="checker" width="20000" height="20000"/>')
    code, details = _status(stub, pb.Model(xml=big))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "64.0 MiB" in details, details
    code, details = _status(stub, pb.Model(xml=_particle(
        asset='<texture name="c" fileright="/etc/hostname"/>')))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "fileright" in details
    model = _load("xml", _particle()).model
    model.opt.integrator = 99
    code, details = _status(stub, pb.Model(mjb=_mjb(model)))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "opt.integrator" in details
    raw = _mjb(_load("xml", _particle()).model)
    at = raw.index(b"Position")
    code, details = _status(stub, pb.Model(mjb=raw[:at] + b"\xff" + raw[at + 1:]))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "not UTF-8" in details
    code, details = _status(stub, pb.Model(xml=_particle().replace('user="0 5 0 10"',
                                                                   'user="0 nan 0 10"')))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "must be finite" in details
    created = stub.CreateAgent(pb.CreateAgentRequest(
        task_id="particle", model=pb.Model(xml=_particle())), timeout=TIMEOUT)
    stub.CloseAgent(pb.CloseAgentRequest(agent_id=created.agent_id), timeout=TIMEOUT)


def test_serve_takes_max_model_memory_in_mib(monkeypatch, capsys):
    from recede.server.tools import cli
    from recede.server.tools import serve as serve_module

    seen = {}
    monkeypatch.setattr(serve_module, "serve", lambda *a, **kw: seen.update(kw) or 0)
    assert cli.main(["serve", "--no-zenoh", "--max-model-memory", "32"]) == 0
    assert seen["max_model_bytes"] == 32 * MIB
    assert cli.main(["serve", "--no-zenoh"]) == 0
    assert seen["max_model_bytes"] == client_models.DEFAULT_MAX_MODEL_MIB * MIB
    assert cli.main(["serve", "--no-zenoh", "--max-model-memory", "0"]) == cli.EXIT_USAGE
    assert "--max-model-memory must be > 0 (MiB), got 0" in capsys.readouterr().err
