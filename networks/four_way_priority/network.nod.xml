<?xml version='1.0' encoding='UTF-8'?>
<nodes>
    <!-- four_way_priority: built by sumo_uasmpc.scenarios.layouts; metres, x east, y north -->
    <node id="C" x="0" y="0" type="priority" radius="8" />
    <node id="N" x="0" y="200" type="priority" />
    <node id="E" x="200" y="0" type="priority" />
    <node id="S" x="0" y="-200" type="priority" />
    <node id="W" x="-200" y="0" type="priority" />
</nodes>
