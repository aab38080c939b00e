<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-42.551436" y="-91.208812" z="15.632848" active="1" name="chin"/>
 <point x="-56.301175" y="-36.753494" z="32.849187" active="1" name="mouth_left"/>
 <point x="-7.751646" y="-48.512694" z="36.323312" active="1" name="mouth_right"/>
 <point x="-30.500094" y="-15.422408" z="63.699475" active="1" name="nose_tip"/>
 <point x="-61.459226" y="45.421326" z="24.882702" active="1" name="left_eye_left"/>
 <point x="-31.979803" y="30.580001" z="43.727372" active="1" name="left_eye_right"/>
 <point x="-16.288642" y="31.164104" z="56.600197" active="1" name="nose_bridge"/>
 <point x="-3.758892" y="25.599552" z="46.139510" active="1" name="right_eye_left"/>
 <point x="29.349965" y="27.228911" z="34.074086" active="1" name="right_eye_right"/>
</PickedPoints>
