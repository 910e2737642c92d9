<?xml version='1.0' encoding='UTF-8'?>
<routes>
    <!-- four_way_priority: background traffic 200 veh/h/lane on every approach lane (minor approaches N2C S2C: 0.5 x that), departures in [0, 150) s, seed 4; pedestrians 0 persons/h/crossing. Ego (added by the bridge, not in this file): left, route S2C C2W, depart 30 s. -->
    <vType id="car" vClass="passenger" length="4.5" width="1.8" minGap="2.5" accel="2.6" decel="4.5" emergencyDecel="9" maxSpeed="50" sigma="0.5" color="yellow" />
    <vType id="truck" vClass="truck" length="12" width="2.5" minGap="3" accel="1.3" decel="4" emergencyDecel="7" maxSpeed="25" sigma="0.5" guiShape="truck" color="blue" />
    <vType id="bus" vClass="bus" length="12" width="2.5" minGap="3" accel="1.2" decel="4" emergencyDecel="7" maxSpeed="22" sigma="0.5" guiShape="bus" color="green" />
    <vType id="motorcycle" vClass="motorcycle" length="2.2" width="0.9" minGap="2" accel="4" decel="7" emergencyDecel="10" maxSpeed="40" sigma="0.5" guiShape="motorcycle" color="red" />
    <vType id="bicycle" vClass="bicycle" length="1.8" width="0.65" minGap="0.5" accel="1.2" decel="3" emergencyDecel="7" maxSpeed="5.5" sigma="0.5" guiShape="bicycle" color="magenta" />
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
    <vehicle id="W2C.0" type="car" route="W2C.left" depart="0.0" departLane="best" departSpeed="max" />
    <vehicle id="E2C.0" type="car" route="E2C.straight" depart="3.8" departLane="best" departSpeed="max" />
    <vehicle id="N2C.0" type="car" route="N2C.straight" depart="6.7" departLane="best" departSpeed="max" />
    <vehicle id="W2C.1" type="car" route="W2C.left" depart="20.0" departLane="best" departSpeed="max" />
    <vehicle id="E2C.1" type="car" route="E2C.left" depart="24.0" departLane="best" departSpeed="max" />
    <vehicle id="W2C.2" type="motorcycle" route="W2C.straight" depart="35.0" departLane="best" departSpeed="max" />
    <vehicle id="S2C.0" type="car" route="S2C.straight" depart="36.2" departLane="best" departSpeed="max" />
    <vehicle id="N2C.1" type="bicycle" route="N2C.straight" depart="41.2" departLane="best" departSpeed="max" />
    <vehicle id="E2C.2" type="car" route="E2C.left" depart="43.7" departLane="best" departSpeed="max" />
    <vehicle id="W2C.3" type="car" route="W2C.right" depart="55.9" departLane="best" departSpeed="max" />
    <vehicle id="E2C.3" type="car" route="E2C.straight" depart="64.9" departLane="best" departSpeed="max" />
    <vehicle id="W2C.4" type="car" route="W2C.straight" depart="73.2" departLane="best" departSpeed="max" />
    <vehicle id="N2C.2" type="motorcycle" route="N2C.left" depart="74.8" departLane="best" departSpeed="max" />
    <vehicle id="S2C.1" type="car" route="S2C.right" depart="75.0" departLane="best" departSpeed="max" />
    <vehicle id="E2C.4" type="car" route="E2C.right" depart="78.9" departLane="best" departSpeed="max" />
    <vehicle id="W2C.5" type="bicycle" route="W2C.straight" depart="93.5" departLane="best" departSpeed="max" />
    <vehicle id="E2C.5" type="car" route="E2C.straight" depart="96.5" departLane="best" departSpeed="max" />
    <vehicle id="S2C.2" type="car" route="S2C.left" depart="105.0" departLane="best" departSpeed="max" />
    <vehicle id="W2C.6" type="car" route="W2C.straight" depart="111.0" departLane="best" departSpeed="max" />
    <vehicle id="E2C.6" type="truck" route="E2C.straight" depart="121.0" departLane="best" departSpeed="max" />
    <vehicle id="N2C.3" type="car" route="N2C.right" depart="122.8" departLane="best" departSpeed="max" />
    <vehicle id="E2C.7" type="car" route="E2C.straight" depart="132.7" departLane="best" departSpeed="max" />
    <vehicle id="W2C.7" type="car" route="W2C.straight" depart="134.0" departLane="best" departSpeed="max" />
    <vehicle id="S2C.3" type="car" route="S2C.straight" depart="149.1" departLane="best" departSpeed="max" />
</routes>
