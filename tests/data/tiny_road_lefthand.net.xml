<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-14T11:01:52.328447+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="tiny_road.nod.xml"/>
        <edge-files value="tiny_road.edg.xml"/>
    </input>

    <output>
        <output-file value="tiny_road_lefthand.net.xml"/>
    </output>

    <processing>
        <offset.disable-normalization value="true"/>
        <lefthand value="true"/>
    </processing>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" lefthand="true" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,100.00,0.00" origBoundary="0.00,0.00,100.00,0.00" projParameter="!"/>

    <edge id="ab" from="a" to="b" priority="-1">
        <lane id="ab_0" index="0" speed="13.89" length="100.00" width="3.50" shape="0.00,5.25 100.00,5.25"/>
        <lane id="ab_1" index="1" speed="13.89" length="100.00" width="3.50" shape="0.00,1.75 100.00,1.75"/>
    </edge>
    <edge id="ba" from="b" to="a" priority="-1">
        <lane id="ba_0" index="0" speed="13.89" length="100.00" width="3.50" shape="100.00,-5.25 0.00,-5.25"/>
        <lane id="ba_1" index="1" speed="13.89" length="100.00" width="3.50" shape="100.00,-1.75 0.00,-1.75"/>
    </edge>

    <junction id="a" type="dead_end" x="0.00" y="0.00" incLanes="ba_0 ba_1" intLanes="" shape="0.00,0.00 0.00,-7.00 0.00,0.00"/>
    <junction id="b" type="dead_end" x="100.00" y="0.00" incLanes="ab_0 ab_1" intLanes="" shape="100.00,0.00 100.00,7.00 100.00,0.00"/>

</net>
