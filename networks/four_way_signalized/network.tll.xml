<?xml version='1.0' encoding='UTF-8'?>
<tlLogics>
    <!-- exclusive pedestrian phase: crossings green only while all vehicles have red -->
    <tlLogic id="C" type="static" programID="0" offset="20">
        <phase duration="30" state="rrrgGgrrrgGgrrrr" />
        <phase duration="4" state="rrryyyrrryyyrrrr" />
        <phase duration="3" state="rrrrrrrrrrrrrrrr" />
        <phase duration="30" state="gGgrrrgGgrrrrrrr" />
        <phase duration="4" state="yyyrrryyyrrrrrrr" />
        <phase duration="3" state="rrrrrrrrrrrrrrrr" />
        <phase duration="12" state="rrrrrrrrrrrrGGGG" />
        <phase duration="6" state="rrrrrrrrrrrrrrrr" />
    </tlLogic>
</tlLogics>
