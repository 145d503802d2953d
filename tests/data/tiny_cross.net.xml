<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-14T10:48:55.890999+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="tiny_cross.nod.xml"/>
        <edge-files value="tiny_cross.edg.xml"/>
    </input>

    <output>
        <output-file value="tiny_cross.net.xml"/>
    </output>

    <processing>
        <offset.disable-normalization value="true"/>
    </processing>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

    <pedestrian>
        <crossings.guess value="true"/>
    </pedestrian>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" walkingareas="true" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="-60.00,-60.00,60.00,60.00" origBoundary="-60.00,-60.00,60.00,60.00" projParameter="!"/>

    <edge id=":c_0" function="internal">
        <lane id=":c_0_0" index="0" disallow="pedestrian" speed="6.62" length="5.00" width="3.50" shape="-1.75,7.50 -2.11,4.98 -3.19,3.19 -3.50,3.00"/>
    </edge>
    <edge id=":c_1" function="internal">
        <lane id=":c_1_0" index="0" disallow="pedestrian" speed="13.89" length="15.00" width="3.50" shape="-1.75,7.50 -1.75,-7.50"/>
    </edge>
    <edge id=":c_2" function="internal">
        <lane id=":c_2_0" index="0" disallow="pedestrian" speed="8.01" length="4.50" width="3.50" shape="-1.75,7.50 -0.92,4.22 -0.26,3.31"/>
    </edge>
    <edge id=":c_12" function="internal">
        <lane id=":c_12_0" index="0" disallow="pedestrian" speed="6.62" length="4.27" width="3.50" shape="-3.50,3.00 -4.98,2.11 -7.50,1.75"/>
    </edge>
    <edge id=":c_13" function="internal">
        <lane id=":c_13_0" index="0" disallow="pedestrian" speed="8.01" length="9.63" width="3.50" shape="-0.26,3.31 1.24,1.24 4.22,-0.92 7.50,-1.75"/>
    </edge>
    <edge id=":c_3" function="internal">
        <lane id=":c_3_0" index="0" disallow="pedestrian" speed="6.62" length="9.27" width="3.50" shape="7.50,1.75 4.98,2.11 3.19,3.19 2.11,4.98 1.75,7.50"/>
    </edge>
    <edge id=":c_4" function="internal">
        <lane id=":c_4_0" index="0" disallow="pedestrian" speed="13.89" length="15.00" width="3.50" shape="7.50,1.75 -7.50,1.75"/>
    </edge>
    <edge id=":c_5" function="internal">
        <lane id=":c_5_0" index="0" disallow="pedestrian" speed="8.01" length="14.13" width="3.50" shape="7.50,1.75 4.22,0.92 1.24,-1.24 -0.92,-4.22 -1.75,-7.50"/>
    </edge>
    <edge id=":c_6" function="internal">
        <lane id=":c_6_0" index="0" disallow="pedestrian" speed="6.62" length="5.00" width="3.50" shape="1.75,-7.50 2.11,-4.98 3.19,-3.19 3.50,-3.00"/>
    </edge>
    <edge id=":c_7" function="internal">
        <lane id=":c_7_0" index="0" disallow="pedestrian" speed="13.89" length="15.00" width="3.50" shape="1.75,-7.50 1.75,7.50"/>
    </edge>
    <edge id=":c_8" function="internal">
        <lane id=":c_8_0" index="0" disallow="pedestrian" speed="8.01" length="4.50" width="3.50" shape="1.75,-7.50 0.92,-4.22 0.26,-3.31"/>
    </edge>
    <edge id=":c_14" function="internal">
        <lane id=":c_14_0" index="0" disallow="pedestrian" speed="6.62" length="4.27" width="3.50" shape="3.50,-3.00 4.98,-2.11 7.50,-1.75"/>
    </edge>
    <edge id=":c_15" function="internal">
        <lane id=":c_15_0" index="0" disallow="pedestrian" speed="8.01" length="9.63" width="3.50" shape="0.26,-3.31 -1.24,-1.24 -4.22,0.92 -7.50,1.75"/>
    </edge>
    <edge id=":c_9" function="internal">
        <lane id=":c_9_0" index="0" disallow="pedestrian" speed="6.62" length="9.27" width="3.50" shape="-7.50,-1.75 -4.98,-2.11 -3.19,-3.19 -2.11,-4.98 -1.75,-7.50"/>
    </edge>
    <edge id=":c_10" function="internal">
        <lane id=":c_10_0" index="0" disallow="pedestrian" speed="13.89" length="15.00" width="3.50" shape="-7.50,-1.75 7.50,-1.75"/>
    </edge>
    <edge id=":c_11" function="internal">
        <lane id=":c_11_0" index="0" disallow="pedestrian" speed="8.01" length="14.13" width="3.50" shape="-7.50,-1.75 -4.22,-0.92 -1.24,1.24 0.92,4.22 1.75,7.50"/>
    </edge>
    <edge id=":c_c0" function="crossing" crossingEdges="cn nc">
        <lane id=":c_c0_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="3.50,5.50 -3.50,5.50" outlineShape="3.50,7.50 -3.60,7.50 -7.50,3.50 -7.50,5.50 -5.50,7.50 -3.50,7.50 -7.50,3.50 7.50,3.50 6.28,3.61 5.28,3.94 4.50,4.50 3.94,5.28 3.61,6.28"/>
    </edge>
    <edge id=":c_c1" function="crossing" crossingEdges="ce ec">
        <lane id=":c_c1_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="5.50,-3.50 5.50,3.50" outlineShape="7.50,-3.50 7.50,3.60 3.50,7.50 5.50,7.50 7.50,5.50 7.50,3.50 3.50,7.50 3.50,-7.50 3.61,-6.28 3.94,-5.28 4.50,-4.50 5.28,-3.94 6.28,-3.61"/>
    </edge>
    <edge id=":c_c2" function="crossing" crossingEdges="cs sc">
        <lane id=":c_c2_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="-3.50,-5.50 3.50,-5.50" outlineShape="-3.50,-7.50 3.60,-7.50 7.50,-3.50 7.50,-5.50 5.50,-7.50 3.50,-7.50 7.50,-3.50 -7.50,-3.50 -6.28,-3.61 -5.28,-3.94 -4.50,-4.50 -3.94,-5.28 -3.61,-6.28"/>
    </edge>
    <edge id=":c_c3" function="crossing" crossingEdges="cw wc">
        <lane id=":c_c3_0" index="0" allow="pedestrian" speed="2.78" length="7.00" width="4.00" shape="-5.50,3.50 -5.50,-3.50" outlineShape="-7.50,3.50 -7.50,-3.60 -3.50,-7.50 -5.50,-7.50 -7.50,-5.50 -7.50,-3.50 -3.50,-7.50 -3.50,7.50 -3.61,6.28 -3.94,5.28 -4.50,4.50 -5.28,3.94 -6.28,3.61"/>
    </edge>
    <edge id=":c_w0" function="walkingarea">
        <lane id=":c_w0_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="-7.50,3.50 -7.50,5.50 -5.50,7.50 -3.50,7.50 -3.61,6.28 -3.94,5.28 -4.50,4.50 -5.28,3.94 -6.28,3.61"/>
    </edge>
    <edge id=":c_w1" function="walkingarea">
        <lane id=":c_w1_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="3.50,7.50 5.50,7.50 7.50,5.50 7.50,3.50 6.28,3.61 5.28,3.94 4.50,4.50 3.94,5.28 3.61,6.28"/>
    </edge>
    <edge id=":c_w2" function="walkingarea">
        <lane id=":c_w2_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="7.50,-3.50 7.50,-5.50 5.50,-7.50 3.50,-7.50 3.61,-6.28 3.94,-5.28 4.50,-4.50 5.28,-3.94 6.28,-3.61"/>
    </edge>
    <edge id=":c_w3" function="walkingarea">
        <lane id=":c_w3_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="-3.50,-7.50 -5.50,-7.50 -7.50,-5.50 -7.50,-3.50 -6.28,-3.61 -5.28,-3.94 -4.50,-4.50 -3.94,-5.28 -3.61,-6.28"/>
    </edge>
    <edge id=":e_w0" function="walkingarea">
        <lane id=":e_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="60.00,3.50 60.00,5.50 60.00,-5.50 60.00,-3.50"/>
    </edge>
    <edge id=":n_w0" function="walkingarea">
        <lane id=":n_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="-3.50,60.00 -5.50,60.00 5.50,60.00 3.50,60.00"/>
    </edge>
    <edge id=":s_w0" function="walkingarea">
        <lane id=":s_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="3.50,-60.00 5.50,-60.00 -5.50,-60.00 -3.50,-60.00"/>
    </edge>
    <edge id=":w_w0" function="walkingarea">
        <lane id=":w_w0_0" index="0" allow="pedestrian" speed="2.78" length="9.00" width="2.00" shape="-60.00,-3.50 -60.00,-5.50 -60.00,5.50 -60.00,3.50"/>
    </edge>

    <edge id="ce" from="c" to="e" priority="-1">
        <lane id="ce_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="7.50,-4.50 60.00,-4.50"/>
        <lane id="ce_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="7.50,-1.75 60.00,-1.75"/>
    </edge>
    <edge id="cn" from="c" to="n" priority="-1">
        <lane id="cn_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="4.50,7.50 4.50,60.00"/>
        <lane id="cn_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="1.75,7.50 1.75,60.00"/>
    </edge>
    <edge id="cs" from="c" to="s" priority="-1">
        <lane id="cs_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="-4.50,-7.50 -4.50,-60.00"/>
        <lane id="cs_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="-1.75,-7.50 -1.75,-60.00"/>
    </edge>
    <edge id="cw" from="c" to="w" priority="-1">
        <lane id="cw_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="-7.50,4.50 -60.00,4.50"/>
        <lane id="cw_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="-7.50,1.75 -60.00,1.75"/>
    </edge>
    <edge id="ec" from="e" to="c" priority="-1">
        <lane id="ec_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="60.00,4.50 7.50,4.50"/>
        <lane id="ec_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="60.00,1.75 7.50,1.75"/>
    </edge>
    <edge id="nc" from="n" to="c" priority="-1">
        <lane id="nc_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="-4.50,60.00 -4.50,7.50"/>
        <lane id="nc_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="-1.75,60.00 -1.75,7.50"/>
    </edge>
    <edge id="sc" from="s" to="c" priority="-1">
        <lane id="sc_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="4.50,-60.00 4.50,-7.50"/>
        <lane id="sc_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="1.75,-60.00 1.75,-7.50"/>
    </edge>
    <edge id="wc" from="w" to="c" priority="-1">
        <lane id="wc_0" index="0" allow="pedestrian" speed="13.89" length="52.50" width="2.00" shape="-60.00,-4.50 -7.50,-4.50"/>
        <lane id="wc_1" index="1" disallow="pedestrian" speed="13.89" length="52.50" width="3.50" shape="-60.00,-1.75 -7.50,-1.75"/>
    </edge>

    <junction id="c" type="priority" x="0.00" y="0.00" incLanes="nc_0 nc_1 ec_0 ec_1 sc_0 sc_1 wc_0 wc_1 :c_w1_0 :c_w2_0 :c_w3_0 :c_w0_0" intLanes=":c_12_0 :c_1_0 :c_13_0 :c_3_0 :c_4_0 :c_5_0 :c_14_0 :c_7_0 :c_15_0 :c_9_0 :c_10_0 :c_11_0 :c_c0_0 :c_c1_0 :c_c2_0 :c_c3_0" shape="-5.50,7.50 5.50,7.50 5.72,6.39 6.00,6.00 6.39,5.72 6.89,5.56 7.50,5.50 7.50,-5.50 6.39,-5.72 6.00,-6.00 5.72,-6.39 5.56,-6.89 5.50,-7.50 -5.50,-7.50 -5.72,-6.39 -6.00,-6.00 -6.39,-5.72 -6.89,-5.56 -7.50,-5.50 -7.50,5.50 -6.39,5.72 -6.00,6.00 -5.72,6.39 -5.56,6.89">
        <request index="0"  response="1000000000000000" foes="1001000100010000" cont="1"/>
        <request index="1"  response="0000000000000000" foes="0101111100110000" cont="0"/>
        <request index="2"  response="0010000011000000" foes="0011110011110000" cont="1"/>
        <request index="3"  response="0001000010000000" foes="0011100010000000" cont="0"/>
        <request index="4"  response="0000000110000111" foes="1010100110000111" cont="0"/>
        <request index="5"  response="0100011110000110" foes="0110011110000110" cont="0"/>
        <request index="6"  response="0010000000000000" foes="0110010000000100" cont="1"/>
        <request index="7"  response="0000000000000000" foes="0101110000111100" cont="0"/>
        <request index="8"  response="1000000000000011" foes="1100110000110011" cont="1"/>
        <request index="9"  response="0100000000000010" foes="1100000000100010" cont="0"/>
        <request index="10" response="0000000111000110" foes="1010000111100110" cont="0"/>
        <request index="11" response="0001000110011110" foes="1001000110011110" cont="0"/>
        <request index="12" response="0000000010000111" foes="0000100010001111" cont="0"/>
        <request index="13" response="0000010000111000" foes="0000010001111100" cont="0"/>
        <request index="14" response="0000000111000010" foes="0000001111100010" cont="0"/>
        <request index="15" response="0000111000010000" foes="0000111100010001" cont="0"/>
    </junction>
    <junction id="e" type="dead_end" x="60.00" y="0.00" incLanes="ce_0 ce_1" intLanes="" shape="60.00,0.00 60.00,-5.50 60.00,0.00"/>
    <junction id="n" type="dead_end" x="0.00" y="60.00" incLanes="cn_0 cn_1" intLanes="" shape="0.00,60.00 5.50,60.00 0.00,60.00"/>
    <junction id="s" type="dead_end" x="0.00" y="-60.00" incLanes="cs_0 cs_1" intLanes="" shape="0.00,-60.00 -5.50,-60.00 0.00,-60.00"/>
    <junction id="w" type="dead_end" x="-60.00" y="0.00" incLanes="cw_0 cw_1" intLanes="" shape="-60.00,0.00 -60.00,5.50 -60.00,0.00"/>

    <junction id=":c_12_0" type="internal" x="-3.50" y="3.00" incLanes=":c_0_0" intLanes=":c_4_0 :c_8_0 :c_c0_0 :c_c3_0"/>
    <junction id=":c_13_0" type="internal" x="-0.26" y="3.31" incLanes=":c_2_0 sc_1" intLanes=":c_4_0 :c_5_0 :c_6_0 :c_7_0 :c_10_0 :c_11_0 :c_c0_0 :c_c1_0"/>
    <junction id=":c_14_0" type="internal" x="3.50" y="-3.00" incLanes=":c_6_0" intLanes=":c_2_0 :c_10_0 :c_c1_0 :c_c2_0"/>
    <junction id=":c_15_0" type="internal" x="0.26" y="-3.31" incLanes=":c_8_0 nc_1" intLanes=":c_0_0 :c_1_0 :c_4_0 :c_5_0 :c_10_0 :c_11_0 :c_c2_0 :c_c3_0"/>

    <connection from="ec" to="cn" fromLane="1" toLane="1" via=":c_3_0" dir="r" state="m"/>
    <connection from="ec" to="cw" fromLane="1" toLane="1" via=":c_4_0" dir="s" state="m"/>
    <connection from="ec" to="cs" fromLane="1" toLane="1" via=":c_5_0" dir="l" state="m"/>
    <connection from="nc" to="cw" fromLane="1" toLane="1" via=":c_0_0" dir="r" state="m"/>
    <connection from="nc" to="cs" fromLane="1" toLane="1" via=":c_1_0" dir="s" state="M"/>
    <connection from="nc" to="ce" fromLane="1" toLane="1" via=":c_2_0" dir="l" state="m"/>
    <connection from="sc" to="ce" fromLane="1" toLane="1" via=":c_6_0" dir="r" state="m"/>
    <connection from="sc" to="cn" fromLane="1" toLane="1" via=":c_7_0" dir="s" state="M"/>
    <connection from="sc" to="cw" fromLane="1" toLane="1" via=":c_8_0" dir="l" state="m"/>
    <connection from="wc" to="cs" fromLane="1" toLane="1" via=":c_9_0" dir="r" state="m"/>
    <connection from="wc" to="ce" fromLane="1" toLane="1" via=":c_10_0" dir="s" state="m"/>
    <connection from="wc" to="cn" fromLane="1" toLane="1" via=":c_11_0" dir="l" state="m"/>

    <connection from=":c_0" to="cw" fromLane="0" toLane="1" via=":c_12_0" dir="r" state="m"/>
    <connection from=":c_12" to="cw" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":c_1" to="cs" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":c_2" to="ce" fromLane="0" toLane="1" via=":c_13_0" dir="l" state="m"/>
    <connection from=":c_13" to="ce" fromLane="0" toLane="1" dir="l" state="m"/>
    <connection from=":c_3" to="cn" fromLane="0" toLane="1" dir="r" state="M"/>
    <connection from=":c_4" to="cw" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":c_5" to="cs" fromLane="0" toLane="1" dir="l" state="M"/>
    <connection from=":c_6" to="ce" fromLane="0" toLane="1" via=":c_14_0" dir="r" state="m"/>
    <connection from=":c_14" to="ce" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":c_7" to="cn" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":c_8" to="cw" fromLane="0" toLane="1" via=":c_15_0" dir="l" state="m"/>
    <connection from=":c_15" to="cw" fromLane="0" toLane="1" dir="l" state="m"/>
    <connection from=":c_9" to="cs" fromLane="0" toLane="1" dir="r" state="M"/>
    <connection from=":c_10" to="ce" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":c_11" to="cn" fromLane="0" toLane="1" dir="l" state="M"/>

    <connection from=":c_c0" to=":c_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":c_c1" to=":c_w1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":c_c2" to=":c_w2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":c_c3" to=":c_w3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":c_w0" to=":c_c3" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":c_w0" to="cw" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="nc" to=":c_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":c_w1" to=":c_c0" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":c_w1" to="cn" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="ec" to=":c_w1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":c_w2" to=":c_c1" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":c_w2" to="ce" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="sc" to=":c_w2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":c_w3" to=":c_c2" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":c_w3" to="cs" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="wc" to=":c_w3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":e_w0" to="ec" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="ce" to=":e_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n_w0" to="nc" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="cn" to=":n_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":s_w0" to="sc" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="cs" to=":s_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":w_w0" to="wc" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="cw" to=":w_w0" fromLane="0" toLane="0" dir="s" state="M"/>
</net>
