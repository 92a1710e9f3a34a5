"""KUKA Fast Robot Interface (FRI): message definitions, framing and a pure-Python client.

Modules: `enums` (wire enumerations), `messages` (per-version protobuf classes built from
one table), `framing` (plain / 2.7 length + CRC-32), `client` (`FriClient`, the robot-arm
HAL over FRI), `bench` (`run_fri_bench`). Import them directly; this package file imports
nothing so that `rus_service.hal.arm` can use `enums` without a cycle.
"""
