<?xml version='1.0' encoding='UTF-8'?>
<routes>
    <!-- four_way_signalized: background traffic 200 veh/h/lane on every approach lane, departures in [0, 150) s, seed 2; pedestrians 100 persons/h/crossing. Ego (added by the bridge, not in this file): left, route S2C C2W, depart 30 s. -->
    <vType id="car" vClass="passenger" length="4.5" width="1.8" minGap="2.5" accel="2.6" decel="4.5" emergencyDecel="9" maxSpeed="50" sigma="0.5" color="yellow" />
    <vType id="truck" vClass="truck" length="12" width="2.5" minGap="3" accel="1.3" decel="4" emergencyDecel="7" maxSpeed="25" sigma="0.5" guiShape="truck" color="blue" />
    <vType id="bus" vClass="bus" length="12" width="2.5" minGap="3" accel="1.2" decel="4" emergencyDecel="7" maxSpeed="22" sigma="0.5" guiShape="bus" color="green" />
    <vType id="motorcycle" vClass="motorcycle" length="2.2" width="0.9" minGap="2" accel="4" decel="7" emergencyDecel="10" maxSpeed="40" sigma="0.5" guiShape="motorcycle" color="red" />
    <vType id="bicycle" vClass="bicycle" length="1.8" width="0.65" minGap="0.5" accel="1.2" decel="3" emergencyDecel="7" maxSpeed="5.5" sigma="0.5" guiShape="bicycle" color="magenta" />
    <vType id="pedestrian" vClass="pedestrian" length="0.3" width="0.5" minGap="0.25" maxSpeed="1.3" color="cyan" />
    <route id="N2C.left" edges="N2C C2E" />
    <route id="N2C.straight" edges="N2C C2S" />
    <route id="N2C.right" edges="N2C C2W" />
    <route id="E2C.left" edges="E2C C2S" />
    <route id="E2C.straight" edges="E2C C2W" />
    <route id="E2C.right" edges="E2C C2N" />
    <route id="S2C.left" edges="S2C C2W" />
    <route id="S2C.straight" edges="S2C C2N" />
    <route id="S2C.right" edges="S2C C2E" />
    <route id="W2C.left" edges="W2C C2N" />
    <route id="W2C.straight" edges="W2C C2E" />
    <route id="W2C.right" edges="W2C C2S" />
    <person id="ped.S2C.0" type="pedestrian" depart="0.0" departPos="161.5">
        <walk from="S2C" to="C2S" arrivalPos="25" />
    </person>
    <vehicle id="N2C.0" type="motorcycle" route="N2C.right" depart="0.2" departLane="best" departSpeed="max" />
    <vehicle id="W2C.0" type="car" route="W2C.straight" depart="2.6" departLane="best" departSpeed="max" />
    <vehicle id="E2C.0" type="car" route="E2C.straight" depart="7.5" departLane="best" departSpeed="max" />
    <vehicle id="S2C.0" type="car" route="S2C.straight" depart="10.4" departLane="best" departSpeed="max" />
    <person id="ped.W2C.0" type="pedestrian" depart="16.2" departPos="161.5">
        <walk from="W2C" to="C2W" arrivalPos="25" />
    </person>
    <vehicle id="W2C.1" type="car" route="W2C.left" depart="20.9" departLane="best" departSpeed="max" />
    <vehicle id="N2C.1" type="car" route="N2C.left" depart="22.6" departLane="best" departSpeed="max" />
    <vehicle id="E2C.1" type="car" route="E2C.left" depart="25.4" departLane="best" departSpeed="max" />
    <person id="ped.N2C.0" type="pedestrian" depart="25.7" departPos="161.5">
        <walk from="N2C" to="C2N" arrivalPos="25" />
    </person>
    <person id="ped.E2C.0" type="pedestrian" depart="32.4" departPos="161.5">
        <walk from="E2C" to="C2E" arrivalPos="25" />
    </person>
    <vehicle id="N2C.2" type="car" route="N2C.straight" depart="37.4" departLane="best" departSpeed="max" />
    <vehicle id="W2C.2" type="car" route="W2C.straight" depart="44.4" departLane="best" departSpeed="max" />
    <vehicle id="E2C.2" type="car" route="E2C.left" depart="45.1" departLane="best" departSpeed="max" />
    <person id="ped.S2C.1" type="pedestrian" depart="46.3" departPos="25">
        <walk from="C2S" to="S2C" arrivalPos="161.5" />
    </person>
    <vehicle id="S2C.1" type="motorcycle" route="S2C.straight" depart="48.8" departLane="best" departSpeed="max" />
    <person id="ped.W2C.1" type="pedestrian" depart="49.3" departPos="25">
        <walk from="C2W" to="W2C" arrivalPos="161.5" />
    </person>
    <vehicle id="N2C.3" type="bicycle" route="N2C.left" depart="52.0" departLane="best" departSpeed="max" />
    <person id="ped.N2C.1" type="pedestrian" depart="52.3" departPos="25">
        <walk from="C2N" to="N2C" arrivalPos="161.5" />
    </person>
    <vehicle id="S2C.2" type="car" route="S2C.left" depart="59.7" departLane="best" departSpeed="max" />
    <vehicle id="W2C.3" type="car" route="W2C.straight" depart="63.6" departLane="best" departSpeed="max" />
    <vehicle id="E2C.3" type="motorcycle" route="E2C.straight" depart="63.7" departLane="best" departSpeed="max" />
    <vehicle id="W2C.4" type="car" route="W2C.right" depart="75.0" departLane="best" departSpeed="max" />
    <person id="ped.E2C.1" type="pedestrian" depart="76.9" departPos="25">
        <walk from="C2E" to="E2C" arrivalPos="161.5" />
    </person>
    <vehicle id="S2C.3" type="car" route="S2C.straight" depart="78.1" departLane="best" departSpeed="max" />
    <vehicle id="N2C.4" type="car" route="N2C.straight" depart="78.2" departLane="best" departSpeed="max" />
    <vehicle id="E2C.4" type="bicycle" route="E2C.straight" depart="82.9" departLane="best" departSpeed="max" />
    <person id="ped.S2C.2" type="pedestrian" depart="87.3" departPos="161.5">
        <walk from="S2C" to="C2S" arrivalPos="25" />
    </person>
    <vehicle id="N2C.5" type="car" route="N2C.straight" depart="92.8" departLane="best" departSpeed="max" />
    <person id="ped.N2C.2" type="pedestrian" depart="94.2" departPos="161.5">
        <walk from="N2C" to="C2N" arrivalPos="25" />
    </person>
    <vehicle id="W2C.5" type="car" route="W2C.straight" depart="94.4" departLane="best" departSpeed="max" />
    <vehicle id="E2C.5" type="car" route="E2C.right" depart="95.9" departLane="best" departSpeed="max" />
    <vehicle id="S2C.4" type="car" route="S2C.straight" depart="97.5" departLane="best" departSpeed="max" />
    <person id="ped.W2C.2" type="pedestrian" depart="98.4" departPos="161.5">
        <walk from="W2C" to="C2W" arrivalPos="25" />
    </person>
    <person id="ped.E2C.2" type="pedestrian" depart="106.3" departPos="161.5">
        <walk from="E2C" to="C2E" arrivalPos="25" />
    </person>
    <vehicle id="N2C.6" type="car" route="N2C.straight" depart="109.2" departLane="best" departSpeed="max" />
    <vehicle id="W2C.6" type="car" route="W2C.straight" depart="113.2" departLane="best" departSpeed="max" />
    <vehicle id="S2C.5" type="car" route="S2C.left" depart="115.5" departLane="best" departSpeed="max" />
    <person id="ped.S2C.3" type="pedestrian" depart="117.8" departPos="25">
        <walk from="C2S" to="S2C" arrivalPos="161.5" />
    </person>
    <vehicle id="E2C.6" type="truck" route="E2C.straight" depart="118.1" departLane="best" departSpeed="max" />
    <vehicle id="N2C.7" type="car" route="N2C.straight" depart="125.8" departLane="best" departSpeed="max" />
    <vehicle id="S2C.6" type="car" route="S2C.right" depart="127.9" departLane="best" departSpeed="max" />
    <person id="ped.N2C.3" type="pedestrian" depart="129.8" departPos="25">
        <walk from="C2N" to="N2C" arrivalPos="161.5" />
    </person>
    <person id="ped.W2C.3" type="pedestrian" depart="129.9" departPos="25">
        <walk from="C2W" to="W2C" arrivalPos="161.5" />
    </person>
    <vehicle id="W2C.7" type="car" route="W2C.left" depart="130.2" departLane="best" departSpeed="max" />
    <vehicle id="E2C.7" type="car" route="E2C.straight" depart="133.0" departLane="best" departSpeed="max" />
    <person id="ped.E2C.3" type="pedestrian" depart="138.9" departPos="25">
        <walk from="C2E" to="E2C" arrivalPos="161.5" />
    </person>
    <vehicle id="S2C.7" type="car" route="S2C.straight" depart="145.6" departLane="best" departSpeed="max" />
</routes>
