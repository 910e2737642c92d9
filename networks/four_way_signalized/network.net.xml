<?xml version="1.0" encoding="UTF-8"?>

<!-- built by sumo_uasmpc.scenarios from network.nod.xml and network.edg.xml and network.tll.xml with netconvert -->
<net version="1.20" junctionCornerDetail="5" walkingareas="true" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="-200.00,-200.00,200.00,200.00" origBoundary="-200.00,-200.00,200.00,200.00" projParameter="!"/>

    <edge id=":C_0" function="internal">
        <lane id=":C_0_0" index="0" disallow="pedestrian" speed="9.19" length="14.91" width="3.50" shape="-1.75,13.50 -2.48,8.36 -4.69,4.69 -8.36,2.48 -9.50,2.32"/>
    </edge>
    <edge id=":C_1" function="internal">
        <lane id=":C_1_0" index="0" disallow="pedestrian" speed="13.89" length="27.00" width="3.50" shape="-1.75,13.50 -1.75,-13.50"/>
    </edge>
    <edge id=":C_2" function="internal">
        <lane id=":C_2_0" index="0" disallow="pedestrian" speed="10.40" length="6.07" width="3.50" shape="-1.75,13.50 -0.89,7.49"/>
    </edge>
    <edge id=":C_12" function="internal">
        <lane id=":C_12_0" index="0" disallow="pedestrian" speed="9.19" length="4.04" width="3.50" shape="-9.50,2.32 -13.50,1.75"/>
    </edge>
    <edge id=":C_13" function="internal">
        <lane id=":C_13_0" index="0" disallow="pedestrian" speed="10.40" length="18.52" width="3.50" shape="-0.89,7.49 -0.80,6.83 2.06,2.06 6.83,-0.80 13.50,-1.75"/>
    </edge>
    <edge id=":C_3" function="internal">
        <lane id=":C_3_0" index="0" disallow="pedestrian" speed="9.19" length="14.91" width="3.50" shape="13.50,1.75 8.36,2.48 4.69,4.69 2.48,8.36 2.32,9.50"/>
    </edge>
    <edge id=":C_4" function="internal">
        <lane id=":C_4_0" index="0" disallow="pedestrian" speed="13.89" length="27.00" width="3.50" shape="13.50,1.75 -13.50,1.75"/>
    </edge>
    <edge id=":C_5" function="internal">
        <lane id=":C_5_0" index="0" disallow="pedestrian" speed="10.40" length="6.07" width="3.50" shape="13.50,1.75 7.49,0.89"/>
    </edge>
    <edge id=":C_14" function="internal">
        <lane id=":C_14_0" index="0" disallow="pedestrian" speed="9.19" length="4.04" width="3.50" shape="2.32,9.50 1.75,13.50"/>
    </edge>
    <edge id=":C_15" function="internal">
        <lane id=":C_15_0" index="0" disallow="pedestrian" speed="10.40" length="18.52" width="3.50" shape="7.49,0.89 6.83,0.80 2.06,-2.06 -0.80,-6.83 -1.75,-13.50"/>
    </edge>
    <edge id=":C_6" function="internal">
        <lane id=":C_6_0" index="0" disallow="pedestrian" speed="9.19" length="14.91" width="3.50" shape="1.75,-13.50 2.48,-8.36 4.69,-4.69 8.36,-2.48 9.50,-2.32"/>
    </edge>
    <edge id=":C_7" function="internal">
        <lane id=":C_7_0" index="0" disallow="pedestrian" speed="13.89" length="27.00" width="3.50" shape="1.75,-13.50 1.75,13.50"/>
    </edge>
    <edge id=":C_8" function="internal">
        <lane id=":C_8_0" index="0" disallow="pedestrian" speed="10.40" length="6.07" width="3.50" shape="1.75,-13.50 0.89,-7.49"/>
    </edge>
    <edge id=":C_16" function="internal">
        <lane id=":C_16_0" index="0" disallow="pedestrian" speed="9.19" length="4.04" width="3.50" shape="9.50,-2.32 13.50,-1.75"/>
    </edge>
    <edge id=":C_17" function="internal">
        <lane id=":C_17_0" index="0" disallow="pedestrian" speed="10.40" length="18.52" width="3.50" shape="0.89,-7.49 0.80,-6.83 -2.06,-2.06 -6.83,0.80 -13.50,1.75"/>
    </edge>
    <edge id=":C_9" function="internal">
        <lane id=":C_9_0" index="0" disallow="pedestrian" speed="9.19" length="14.91" width="3.50" shape="-13.50,-1.75 -8.36,-2.48 -4.69,-4.69 -2.48,-8.36 -2.32,-9.50"/>
    </edge>
    <edge id=":C_10" function="internal">
        <lane id=":C_10_0" index="0" disallow="pedestrian" speed="13.89" length="27.00" width="3.50" shape="-13.50,-1.75 13.50,-1.75"/>
    </edge>
    <edge id=":C_11" function="internal">
        <lane id=":C_11_0" index="0" disallow="pedestrian" speed="10.40" length="6.07" width="3.50" shape="-13.50,-1.75 -7.49,-0.89"/>
    </edge>
    <edge id=":C_18" function="internal">
        <lane id=":C_18_0" index="0" disallow="pedestrian" speed="9.19" length="4.04" width="3.50" shape="-2.32,-9.50 -1.75,-13.50"/>
    </edge>
    <edge id=":C_19" function="internal">
        <lane id=":C_19_0" index="0" disallow="pedestrian" speed="10.40" length="18.52" width="3.50" shape="-7.49,-0.89 -6.83,-0.80 -2.06,2.06 0.80,6.83 1.75,13.50"/>
    </edge>
    <edge id=":C_c0" function="crossing" crossingEdges="C2N N2C">
        <lane id=":C_c0_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="3.50,11.50 -3.50,11.50" outlineShape="3.50,13.50 -3.50,13.50 -3.78,10.44 -4.09,9.50 4.09,9.50 3.78,10.44"/>
    </edge>
    <edge id=":C_c1" function="crossing" crossingEdges="C2E E2C">
        <lane id=":C_c1_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="11.50,-3.50 11.50,3.50" outlineShape="13.50,-3.50 13.50,3.50 10.44,3.78 9.50,4.09 9.50,-4.09 10.44,-3.78"/>
    </edge>
    <edge id=":C_c2" function="crossing" crossingEdges="C2S S2C">
        <lane id=":C_c2_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="-3.50,-11.50 3.50,-11.50" outlineShape="-3.50,-13.50 3.50,-13.50 3.78,-10.44 4.09,-9.50 -4.09,-9.50 -3.78,-10.44"/>
    </edge>
    <edge id=":C_c3" function="crossing" crossingEdges="C2W W2C">
        <lane id=":C_c3_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="-11.50,3.50 -11.50,-3.50" outlineShape="-13.50,3.50 -13.50,-3.50 -10.44,-3.78 -9.50,-4.09 -9.50,4.09 -10.44,3.78"/>
    </edge>
    <edge id=":C_w0" function="walkingarea">
        <lane id=":C_w0_0" index="0" allow="pedestrian" speed="2.78" length="8.82" width="4.00" shape="-13.50,3.50 -13.50,5.50 -5.50,13.50 -3.50,13.50 -3.78,10.44 -4.61,7.94 -6.00,6.00 -7.94,4.61 -10.44,3.78"/>
    </edge>
    <edge id=":C_w1" function="walkingarea">
        <lane id=":C_w1_0" index="0" allow="pedestrian" speed="2.78" length="8.82" width="4.00" shape="3.50,13.50 5.50,13.50 13.50,5.50 13.50,3.50 10.44,3.78 7.94,4.61 6.00,6.00 4.61,7.94 3.78,10.44"/>
    </edge>
    <edge id=":C_w2" function="walkingarea">
        <lane id=":C_w2_0" index="0" allow="pedestrian" speed="2.78" length="8.82" width="4.00" shape="13.50,-3.50 13.50,-5.50 5.50,-13.50 3.50,-13.50 3.78,-10.44 4.61,-7.94 6.00,-6.00 7.94,-4.61 10.44,-3.78"/>
    </edge>
    <edge id=":C_w3" function="walkingarea">
        <lane id=":C_w3_0" index="0" allow="pedestrian" speed="2.78" length="8.82" width="4.00" shape="-3.50,-13.50 -5.50,-13.50 -13.50,-5.50 -13.50,-3.50 -10.44,-3.78 -7.94,-4.61 -6.00,-6.00 -4.61,-7.94 -3.78,-10.44"/>
    </edge>
    <edge id=":E_w0" function="walkingarea">
        <lane id=":E_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="200.00,3.50 200.00,5.50 200.00,-5.50 200.00,-3.50"/>
    </edge>
    <edge id=":N_w0" function="walkingarea">
        <lane id=":N_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="-3.50,200.00 -5.50,200.00 5.50,200.00 3.50,200.00"/>
    </edge>
    <edge id=":S_w0" function="walkingarea">
        <lane id=":S_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="3.50,-200.00 5.50,-200.00 -5.50,-200.00 -3.50,-200.00"/>
    </edge>
    <edge id=":W_w0" function="walkingarea">
        <lane id=":W_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="-200.00,-3.50 -200.00,-5.50 -200.00,5.50 -200.00,3.50"/>
    </edge>

    <edge id="C2E" from="C" to="E" priority="3">
        <lane id="C2E_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="13.50,-4.50 200.00,-4.50"/>
        <lane id="C2E_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="13.50,-1.75 200.00,-1.75"/>
    </edge>
    <edge id="C2N" from="C" to="N" priority="1">
        <lane id="C2N_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="4.50,13.50 4.50,200.00"/>
        <lane id="C2N_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="1.75,13.50 1.75,200.00"/>
    </edge>
    <edge id="C2S" from="C" to="S" priority="1">
        <lane id="C2S_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="-4.50,-13.50 -4.50,-200.00"/>
        <lane id="C2S_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="-1.75,-13.50 -1.75,-200.00"/>
    </edge>
    <edge id="C2W" from="C" to="W" priority="3">
        <lane id="C2W_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="-13.50,4.50 -200.00,4.50"/>
        <lane id="C2W_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="-13.50,1.75 -200.00,1.75"/>
    </edge>
    <edge id="E2C" from="E" to="C" priority="3">
        <lane id="E2C_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="200.00,4.50 13.50,4.50"/>
        <lane id="E2C_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="200.00,1.75 13.50,1.75"/>
    </edge>
    <edge id="N2C" from="N" to="C" priority="1">
        <lane id="N2C_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="-4.50,200.00 -4.50,13.50"/>
        <lane id="N2C_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="-1.75,200.00 -1.75,13.50"/>
    </edge>
    <edge id="S2C" from="S" to="C" priority="1">
        <lane id="S2C_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="4.50,-200.00 4.50,-13.50"/>
        <lane id="S2C_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="1.75,-200.00 1.75,-13.50"/>
    </edge>
    <edge id="W2C" from="W" to="C" priority="3">
        <lane id="W2C_0" index="0" allow="pedestrian" speed="13.89" length="186.50" width="2.00" shape="-200.00,-4.50 -13.50,-4.50"/>
        <lane id="W2C_1" index="1" disallow="pedestrian" speed="13.89" length="186.50" width="3.50" shape="-200.00,-1.75 -13.50,-1.75"/>
    </edge>

    <tlLogic id="C" type="static" programID="0" offset="20">
        <phase duration="30" state="rrrgGgrrrgGgrrrr"/>
        <phase duration="4"  state="rrryyyrrryyyrrrr"/>
        <phase duration="3"  state="rrrrrrrrrrrrrrrr"/>
        <phase duration="30" state="gGgrrrgGgrrrrrrr"/>
        <phase duration="4"  state="yyyrrryyyrrrrrrr"/>
        <phase duration="3"  state="rrrrrrrrrrrrrrrr"/>
        <phase duration="12" state="rrrrrrrrrrrrGGGG"/>
        <phase duration="6"  state="rrrrrrrrrrrrrrrr"/>
    </tlLogic>

    <junction id="C" type="traffic_light" x="0.00" y="0.00" incLanes="N2C_0 N2C_1 E2C_0 E2C_1 S2C_0 S2C_1 W2C_0 W2C_1 :C_w1_0 :C_w2_0 :C_w3_0 :C_w0_0" intLanes=":C_12_0 :C_1_0 :C_13_0 :C_14_0 :C_4_0 :C_15_0 :C_16_0 :C_7_0 :C_17_0 :C_18_0 :C_10_0 :C_19_0 :C_c0_0 :C_c1_0 :C_c2_0 :C_c3_0" shape="-5.50,13.50 5.50,13.50 5.72,11.06 6.39,9.06 7.50,7.50 9.06,6.39 11.06,5.72 13.50,5.50 13.50,-5.50 11.06,-5.72 9.06,-6.39 7.50,-7.50 6.39,-9.06 5.72,-11.06 5.50,-13.50 -5.50,-13.50 -5.72,-11.06 -6.39,-9.06 -7.50,-7.50 -9.06,-6.39 -11.06,-5.72 -13.50,-5.50 -13.50,5.50 -11.06,5.72 -9.06,6.39 -7.50,7.50 -6.39,9.06 -5.72,11.06" radius="8.00">
        <request index="0"  response="1001000000010000" foes="1001000100010000" cont="1"/>
        <request index="1"  response="0101111000110000" foes="0101111100110000" cont="0"/>
        <request index="2"  response="0011110011110000" foes="0011110011110000" cont="1"/>
        <request index="3"  response="0011000000000000" foes="0011100010000000" cont="1"/>
        <request index="4"  response="1010000100000101" foes="1010100110000111" cont="0"/>
        <request index="5"  response="0110011100000100" foes="0110011110000110" cont="1"/>
        <request index="6"  response="0110010000000000" foes="0110010000000100" cont="1"/>
        <request index="7"  response="0101110000111000" foes="0101110000111100" cont="0"/>
        <request index="8"  response="1100110000110011" foes="1100110000110011" cont="1"/>
        <request index="9"  response="1100000000000000" foes="1100000000100010" cont="1"/>
        <request index="10" response="1010000101000100" foes="1010000111100110" cont="0"/>
        <request index="11" response="1001000100011100" foes="1001000110011110" cont="1"/>
        <request index="12" response="0000000000000000" foes="0000100010001111" cont="0"/>
        <request index="13" response="0000000000000000" foes="0000010001111100" cont="0"/>
        <request index="14" response="0000000000000000" foes="0000001111100010" cont="0"/>
        <request index="15" response="0000000000000000" foes="0000111100010001" cont="0"/>
    </junction>
    <junction id="E" type="dead_end" x="200.00" y="0.00" incLanes="C2E_0 C2E_1" intLanes="" shape="200.00,0.00 200.00,-5.50 200.00,0.00"/>
    <junction id="N" type="dead_end" x="0.00" y="200.00" incLanes="C2N_0 C2N_1" intLanes="" shape="0.00,200.00 5.50,200.00 0.00,200.00"/>
    <junction id="S" type="dead_end" x="0.00" y="-200.00" incLanes="C2S_0 C2S_1" intLanes="" shape="0.00,-200.00 -5.50,-200.00 0.00,-200.00"/>
    <junction id="W" type="dead_end" x="-200.00" y="0.00" incLanes="C2W_0 C2W_1" intLanes="" shape="-200.00,0.00 -200.00,5.50 -200.00,0.00"/>

    <junction id=":C_12_0" type="internal" x="-9.50" y="2.32" incLanes=":C_0_0" intLanes=":C_4_0 :C_8_0 :C_c0_0 :C_c3_0"/>
    <junction id=":C_13_0" type="internal" x="-0.89" y="7.49" incLanes=":C_2_0 S2C_1" intLanes=":C_4_0 :C_5_0 :C_6_0 :C_7_0 :C_10_0 :C_11_0 :C_c0_0 :C_c1_0"/>
    <junction id=":C_14_0" type="internal" x="2.32" y="9.50" incLanes=":C_3_0" intLanes=":C_7_0 :C_11_0 :C_c0_0 :C_c1_0"/>
    <junction id=":C_15_0" type="internal" x="7.49" y="0.89" incLanes=":C_5_0 W2C_1" intLanes=":C_1_0 :C_2_0 :C_7_0 :C_8_0 :C_9_0 :C_10_0 :C_c1_0 :C_c2_0"/>
    <junction id=":C_16_0" type="internal" x="9.50" y="-2.32" incLanes=":C_6_0" intLanes=":C_2_0 :C_10_0 :C_c1_0 :C_c2_0"/>
    <junction id=":C_17_0" type="internal" x="0.89" y="-7.49" incLanes=":C_8_0 N2C_1" intLanes=":C_0_0 :C_1_0 :C_4_0 :C_5_0 :C_10_0 :C_11_0 :C_c2_0 :C_c3_0"/>
    <junction id=":C_18_0" type="internal" x="-2.32" y="-9.50" incLanes=":C_9_0" intLanes=":C_1_0 :C_5_0 :C_c2_0 :C_c3_0"/>
    <junction id=":C_19_0" type="internal" x="-7.49" y="-0.89" incLanes=":C_11_0 E2C_1" intLanes=":C_1_0 :C_2_0 :C_3_0 :C_4_0 :C_7_0 :C_8_0 :C_c0_0 :C_c3_0"/>

    <connection from="E2C" to="C2N" fromLane="1" toLane="1" via=":C_3_0" tl="C" linkIndex="3" dir="r" state="o"/>
    <connection from="E2C" to="C2W" fromLane="1" toLane="1" via=":C_4_0" tl="C" linkIndex="4" dir="s" state="o"/>
    <connection from="E2C" to="C2S" fromLane="1" toLane="1" via=":C_5_0" tl="C" linkIndex="5" dir="l" state="o"/>
    <connection from="N2C" to="C2W" fromLane="1" toLane="1" via=":C_0_0" tl="C" linkIndex="0" dir="r" state="o"/>
    <connection from="N2C" to="C2S" fromLane="1" toLane="1" via=":C_1_0" tl="C" linkIndex="1" dir="s" state="o"/>
    <connection from="N2C" to="C2E" fromLane="1" toLane="1" via=":C_2_0" tl="C" linkIndex="2" dir="l" state="o"/>
    <connection from="S2C" to="C2E" fromLane="1" toLane="1" via=":C_6_0" tl="C" linkIndex="6" dir="r" state="o"/>
    <connection from="S2C" to="C2N" fromLane="1" toLane="1" via=":C_7_0" tl="C" linkIndex="7" dir="s" state="o"/>
    <connection from="S2C" to="C2W" fromLane="1" toLane="1" via=":C_8_0" tl="C" linkIndex="8" dir="l" state="o"/>
    <connection from="W2C" to="C2S" fromLane="1" toLane="1" via=":C_9_0" tl="C" linkIndex="9" dir="r" state="o"/>
    <connection from="W2C" to="C2E" fromLane="1" toLane="1" via=":C_10_0" tl="C" linkIndex="10" dir="s" state="o"/>
    <connection from="W2C" to="C2N" fromLane="1" toLane="1" via=":C_11_0" tl="C" linkIndex="11" dir="l" state="o"/>

    <connection from=":C_0" to="C2W" fromLane="0" toLane="1" via=":C_12_0" dir="r" state="m"/>
    <connection from=":C_12" to="C2W" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":C_1" to="C2S" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_2" to="C2E" fromLane="0" toLane="1" via=":C_13_0" dir="l" state="m"/>
    <connection from=":C_13" to="C2E" fromLane="0" toLane="1" dir="l" state="m"/>
    <connection from=":C_3" to="C2N" fromLane="0" toLane="1" via=":C_14_0" dir="r" state="m"/>
    <connection from=":C_14" to="C2N" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":C_4" to="C2W" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_5" to="C2S" fromLane="0" toLane="1" via=":C_15_0" dir="l" state="m"/>
    <connection from=":C_15" to="C2S" fromLane="0" toLane="1" dir="l" state="m"/>
    <connection from=":C_6" to="C2E" fromLane="0" toLane="1" via=":C_16_0" dir="r" state="m"/>
    <connection from=":C_16" to="C2E" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":C_7" to="C2N" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_8" to="C2W" fromLane="0" toLane="1" via=":C_17_0" dir="l" state="m"/>
    <connection from=":C_17" to="C2W" fromLane="0" toLane="1" dir="l" state="m"/>
    <connection from=":C_9" to="C2S" fromLane="0" toLane="1" via=":C_18_0" dir="r" state="m"/>
    <connection from=":C_18" to="C2S" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":C_10" to="C2E" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_11" to="C2N" fromLane="0" toLane="1" via=":C_19_0" dir="l" state="m"/>
    <connection from=":C_19" to="C2N" fromLane="0" toLane="1" dir="l" state="m"/>

    <connection from=":C_c0" to=":C_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_c1" to=":C_w1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_c2" to=":C_w2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_c3" to=":C_w3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w0" to=":C_c3" fromLane="0" toLane="0" tl="C" linkIndex="15" dir="s" state="M"/>
    <connection from=":C_w0" to="C2W" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="N2C" to=":C_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w1" to=":C_c0" fromLane="0" toLane="0" tl="C" linkIndex="12" dir="s" state="M"/>
    <connection from=":C_w1" to="C2N" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="E2C" to=":C_w1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w2" to=":C_c1" fromLane="0" toLane="0" tl="C" linkIndex="13" dir="s" state="M"/>
    <connection from=":C_w2" to="C2E" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="S2C" to=":C_w2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w3" to=":C_c2" fromLane="0" toLane="0" tl="C" linkIndex="14" dir="s" state="M"/>
    <connection from=":C_w3" to="C2S" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="W2C" to=":C_w3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":E_w0" to="E2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2E" to=":E_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":N_w0" to="N2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2N" to=":N_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":S_w0" to="S2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2S" to=":S_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":W_w0" to="W2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2W" to=":W_w0" fromLane="0" toLane="0" dir="s" state="M"/>
</net>
