<?xml version='1.0' encoding='UTF-8'?>
<routes>
    <!-- scenario four_way_signalized: background traffic 200 veh/h/lane on every approach lane (1 lane per approach, 4 approaches), departures in [0, 120) s, seed 20240611; turning shares {'straight': 0.6, 'left': 0.2, 'right': 0.2}; vehicle types: cars, and on E-W through movements {'car': 0.6, 'truck': 0.25, 'bus': 0.15}. Ego (added by the bridge, not in this file): route S2C C2W, depart 30 s. -->
    <vType id="car" vClass="passenger" length="4.5" width="1.8" minGap="2.5" accel="2.6" decel="4.5" emergencyDecel="9" maxSpeed="50" sigma="0.5" color="yellow" />
    <vType id="truck" vClass="truck" length="12" width="2.5" minGap="3" accel="1.3" decel="4" emergencyDecel="7" maxSpeed="25" sigma="0.5" guiShape="truck" color="blue" />
    <vType id="bus" vClass="bus" length="12" width="2.5" minGap="3" accel="1.2" decel="4" emergencyDecel="7" maxSpeed="22" sigma="0.5" guiShape="bus" color="green" />
    <route id="N_straight" edges="N2C C2S" />
    <route id="N_left" edges="N2C C2E" />
    <route id="N_right" edges="N2C C2W" />
    <route id="E_straight" edges="E2C C2W" />
    <route id="E_left" edges="E2C C2S" />
    <route id="E_right" edges="E2C C2N" />
    <route id="S_straight" edges="S2C C2N" />
    <route id="S_left" edges="S2C C2W" />
    <route id="S_right" edges="S2C C2E" />
    <route id="W_straight" edges="W2C C2E" />
    <route id="W_left" edges="W2C C2N" />
    <route id="W_right" edges="W2C C2S" />
    <vehicle id="W.0" type="car" route="W_left" depart="0.0" departLane="best" departSpeed="max" />
    <vehicle id="S.0" type="car" route="S_left" depart="1.4" departLane="best" departSpeed="max" />
    <vehicle id="E.0" type="car" route="E_left" depart="13.3" departLane="best" departSpeed="max" />
    <vehicle id="N.0" type="car" route="N_left" depart="14.7" departLane="best" departSpeed="max" />
    <vehicle id="W.1" type="car" route="W_left" depart="21.6" departLane="best" departSpeed="max" />
    <vehicle id="E.1" type="car" route="E_left" depart="22.9" departLane="best" departSpeed="max" />
    <vehicle id="N.1" type="car" route="N_straight" depart="34.4" departLane="best" departSpeed="max" />
    <vehicle id="W.2" type="car" route="W_straight" depart="36.4" departLane="best" departSpeed="max" />
    <vehicle id="E.2" type="car" route="E_straight" depart="40.1" departLane="best" departSpeed="max" />
    <vehicle id="S.1" type="car" route="S_straight" depart="41.8" departLane="best" departSpeed="max" />
    <vehicle id="N.2" type="car" route="N_right" depart="46.9" departLane="best" departSpeed="max" />
    <vehicle id="W.3" type="car" route="W_right" depart="58.7" departLane="best" departSpeed="max" />
    <vehicle id="S.2" type="car" route="S_right" depart="61.0" departLane="best" departSpeed="max" />
    <vehicle id="E.3" type="car" route="E_right" depart="61.5" departLane="best" departSpeed="max" />
    <vehicle id="N.3" type="car" route="N_straight" depart="63.7" departLane="best" departSpeed="max" />
    <vehicle id="W.4" type="car" route="W_straight" depart="74.0" departLane="best" departSpeed="max" />
    <vehicle id="S.3" type="car" route="S_straight" depart="75.1" departLane="best" departSpeed="max" />
    <vehicle id="E.4" type="bus" route="E_straight" depart="78.8" departLane="best" departSpeed="max" />
    <vehicle id="N.4" type="car" route="N_straight" depart="87.9" departLane="best" departSpeed="max" />
    <vehicle id="W.5" type="truck" route="W_straight" depart="93.4" departLane="best" departSpeed="max" />
    <vehicle id="S.4" type="car" route="S_straight" depart="99.2" departLane="best" departSpeed="max" />
    <vehicle id="E.5" type="car" route="E_straight" depart="100.1" departLane="best" departSpeed="max" />
    <vehicle id="N.5" type="car" route="N_straight" depart="107.4" departLane="best" departSpeed="max" />
    <vehicle id="W.6" type="bus" route="W_straight" depart="109.8" departLane="best" departSpeed="max" />
    <vehicle id="E.6" type="truck" route="E_straight" depart="113.6" departLane="best" departSpeed="max" />
    <vehicle id="S.5" type="car" route="S_straight" depart="116.2" departLane="best" departSpeed="max" />
</routes>
